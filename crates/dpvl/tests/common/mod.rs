//! Helpers shared by the end-to-end tests: run the `dpvl` binary, make a scratch folder, and
//! check that a failure is a clean error (exit 1 with a message), never a panic (exit 101).
// Each test file uses its own subset of these.
#![allow(dead_code)]

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

pub fn dpvl(args: &[&str]) -> Output {
    dpvl_with_stdin(args, "")
}

pub fn dpvl_with_stdin(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_dpvl"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

/// A fresh, empty scratch folder for one test.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dpvl-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The run succeeded; its stdout.
pub fn ok(o: &Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).to_string()
}

pub fn fails_cleanly(o: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "stderr: {err}");
    assert!(err.contains(needle), "expected '{needle}' in: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// Whether every floating-point tensor of a loaded model file is stored in fp16.
pub fn floats_are_fp16(tensors: &std::collections::HashMap<String, tch::Tensor>) -> bool {
    tensors
        .values()
        .filter(|t| t.is_floating_point())
        .all(|t| t.kind() == tch::Kind::Half)
}

/// The bundled ape model.
pub const APE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../assets/models/obj_000001.ply"
);

/// `count` synthetic images of the embedded ape on procedural backgrounds (as `dpvl demo`
/// makes its held-out set) at `seed`, written into `dir` (which must not exist) and opened.
pub fn procedural_ape_images(
    dir: &std::path::Path,
    count: usize,
    seed: u64,
) -> dpvl_data::BopDataset {
    let target = dpvl_render::compose::SceneObject::new(1, dpvl::assets::ape_mesh()).unwrap();
    let job = dpvl_render::dataset::SynthJob {
        cfg: dpvl_render::compose::SynthConfig {
            poses: dpvl::assets::shipped_ape_poses(),
            ..Default::default()
        },
        count,
        seed,
        target: &target,
        distractors: &[],
        backgrounds: &dpvl_render::background::Backgrounds::Procedural,
    };
    dpvl_render::dataset::write_synthetic_dataset(dir, &job, |_| {}).unwrap();
    dpvl_data::BopDataset::open(dir).unwrap()
}

/// The data rows logged so far in a run folder's `log.csv`, whole rows only (a row being
/// written may be seen half-way).
pub fn logged_steps(run: &std::path::Path) -> usize {
    let log = std::fs::read_to_string(run.join("log.csv")).unwrap_or_default();
    let rows = log.lines().count().saturating_sub(1);
    rows - usize::from(!log.is_empty() && !log.ends_with('\n') && rows > 0)
}

/// Runs `dpvl args`, sends it `signal` (`INT` or `TERM`, by its PID) once `run`'s log holds
/// `after` steps, and returns how it ended. The process is killed if the test fails first.
pub fn signalled(args: &[String], run: &std::path::Path, after: usize, signal: &str) -> Output {
    struct KillOnDrop(Option<std::process::Child>);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            if let Some(c) = &mut self.0 {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
    let mut child = KillOnDrop(Some(
        Command::new(env!("CARGO_BIN_EXE_dpvl"))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    ));
    let start = std::time::Instant::now();
    while logged_steps(run) < after {
        let c = child.0.as_mut().unwrap();
        assert!(
            c.try_wait().unwrap().is_none(),
            "the run ended before the signal"
        );
        assert!(
            start.elapsed().as_secs() < 600,
            "the run never reached step {after}"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let pid = child.0.as_ref().unwrap().id().to_string();
    let sent = Command::new("kill")
        .args([format!("-{signal}"), pid])
        .status()
        .unwrap();
    assert!(sent.success(), "kill -{signal} failed");
    child.0.take().unwrap().wait_with_output().unwrap()
}
