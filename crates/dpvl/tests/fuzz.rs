//! A bounded mutation fuzzer for the readers of user files: PLY (ASCII and binary), BOP JSON
//! (scene_gt, scene_camera, scene_gt_info, models_info), BOP results CSV, and `dpvl pnp`'s
//! JSON. Valid seeds are mutated (bytes flipped, inserted, deleted, duplicated; numbers
//! replaced by extremes) with a fixed seed; every reader must return, Ok or Err, without a
//! panic, within a time limit (a hang fails the test with the input that caused it). Each
//! target runs a fixed count of inputs (20,000; `DPVL_FUZZ_INPUTS=N` for a longer session), so
//! CI's time is bounded; the counts are printed.

use dpvl_data::Mesh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

const INPUTS_PER_TARGET: usize = 20_000;
/// The longest one input may take: a reader that spins past it hangs.
const HANG: Duration = Duration::from_secs(20);

const EXTREMES: [&str; 10] = [
    "1e308",
    "-1e308",
    "1e400",
    "NaN",
    "inf",
    "-0",
    "0",
    "99999999999999999999",
    "-1",
    "1e-320",
];
const BYTES: &[u8] = b"0123456789-+.eE[]{},:\" \n\t\0\xff";

/// One random edit of `input`.
fn mutate(rng: &mut ChaCha8Rng, input: &[u8]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        let n = v.len();
        let at = if n == 0 { 0 } else { rng.gen_range(0..n) };
        match rng.gen_range(0..6) {
            0 if n > 0 => v[at] = BYTES[rng.gen_range(0..BYTES.len())],
            1 => v.insert(at.min(n), BYTES[rng.gen_range(0..BYTES.len())]),
            2 if n > 0 => {
                let end = (at + rng.gen_range(1..16)).min(n);
                v.drain(at..end);
            }
            3 if n > 0 => {
                let end = (at + rng.gen_range(1..32)).min(n);
                let piece: Vec<u8> = v[at..end].to_vec();
                v.splice(at..at, piece);
            }
            4 => {
                // A number (a run of digits, signs, dots) becomes an extreme.
                let is_num = |c: u8| c.is_ascii_digit() || b"-+.eE".contains(&c);
                if let Some(s) = (at..n).find(|&i| v[i].is_ascii_digit()) {
                    let mut e = s;
                    while e < n && is_num(v[e]) {
                        e += 1;
                    }
                    let x = EXTREMES[rng.gen_range(0..EXTREMES.len())]
                        .as_bytes()
                        .to_vec();
                    v.splice(s..e, x);
                }
            }
            _ if n > 0 => v.truncate(at),
            _ => {}
        }
    }
    v
}

/// Runs `target` on `count` mutations of the seeds in a worker thread, failing on a panic
/// (with the input) or a hang (with the input it was stuck on). Returns the inputs run.
fn fuzz(
    name: &str,
    seeds: Vec<Vec<u8>>,
    count: usize,
    target: impl Fn(&[u8]) + Send + 'static,
) -> usize {
    let count = std::env::var("DPVL_FUZZ_INPUTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(count);
    let current = Arc::new(Mutex::new(Vec::new()));
    let (tick, ticks) = mpsc::channel::<std::thread::Result<()>>();
    let shared = current.clone();
    std::thread::spawn(move || {
        let mut rng = ChaCha8Rng::seed_from_u64(0x00F0_220F);
        for i in 0..count {
            let seed = &seeds[i % seeds.len()];
            let input = mutate(&mut rng, seed);
            *shared.lock().unwrap() = input.clone();
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| target(&input)));
            if tick.send(r).is_err() {
                return;
            }
        }
    });
    let show = |b: &[u8]| String::from_utf8_lossy(&b[..b.len().min(2000)]).to_string();
    for i in 0..count {
        match ticks.recv_timeout(HANG) {
            Ok(Ok(())) => {}
            Ok(Err(_)) => panic!(
                "{name}: input {i} panicked:\n{}",
                show(&current.lock().unwrap())
            ),
            Err(_) => panic!(
                "{name}: input {i} ran past {HANG:?}:\n{}",
                show(&current.lock().unwrap())
            ),
        }
    }
    eprintln!("fuzz {name}: {count} inputs, no panic, no hang");
    count
}

const ASCII_PLY: &str = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 4\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n10 0 0\n0 10 0\n0 0 10\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n";

fn binary_ply() -> Vec<u8> {
    let mut v = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
    for p in [
        [0f32, 0.0, 0.0],
        [10.0, 0.0, 0.0],
        [0.0, 10.0, 0.0],
        [0.0, 0.0, 10.0],
    ] {
        for c in p {
            v.extend(c.to_le_bytes());
        }
    }
    for f in [[0i32, 1, 2], [0, 1, 3]] {
        v.push(3);
        for i in f {
            v.extend(i.to_le_bytes());
        }
    }
    v
}

#[test]
fn the_ply_reader_never_panics_or_hangs() {
    let n = fuzz(
        "PLY",
        vec![ASCII_PLY.as_bytes().to_vec(), binary_ply()],
        INPUTS_PER_TARGET,
        |b| {
            let _ = Mesh::parse_ply(b, "fuzz.ply");
        },
    );
    assert!(n >= 1);
}

#[test]
fn the_results_csv_reader_never_panics_or_hangs() {
    let seed = "scene_id,im_id,obj_id,score,R,t,time\n2,3,1,0.9,1 0 0 0 1 0 0 0 1,10 -20 500,0.1\n2,4,5,0.5,0 -1 0 1 0 0 0 0 1,0 0 900,-1\n";
    fuzz("results CSV", vec![seed.into()], INPUTS_PER_TARGET, |b| {
        let _ = dpvl_data::results::parse_results(&String::from_utf8_lossy(b), Path::new("r.csv"));
    });
}

#[test]
fn the_models_info_reader_never_panics_or_hangs() {
    let seed = r#"{"1": {"diameter": 102.09, "min_x": -37.9, "min_y": -38.8, "min_z": -45.9, "size_x": 75.9, "size_y": 77.6, "size_z": 91.8}, "10": {"diameter": 201.4, "min_x": -52.2, "min_y": -38.7, "min_z": -70.8, "size_x": 104.4, "size_y": 77.4, "size_z": 141.6, "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}"#;
    fuzz(
        "models_info.json",
        vec![seed.into()],
        INPUTS_PER_TARGET,
        |b| {
            let _ =
                dpvl_data::bop::parse_models_info(&String::from_utf8_lossy(b), "models_info.json");
        },
    );
}

/// scene_gt, scene_camera and scene_gt_info of one scene, mutated one file at a time and read
/// through `Scene::open`.
#[test]
fn the_bop_scene_reader_never_panics_or_hangs() {
    let root: PathBuf = std::env::temp_dir().join(format!("dpvl-fuzz-bop-{}", std::process::id()));
    let dir = root.join("000002");
    std::fs::create_dir_all(&dir).unwrap();
    let files = [
        (
            "scene_gt.json",
            r#"{"3": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [10, -20, 500], "obj_id": 1}], "4": [{"cam_R_m2c": [0, -1, 0, 1, 0, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 900], "obj_id": 5}]}"#,
        ),
        (
            "scene_camera.json",
            r#"{"3": {"cam_K": [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1], "depth_scale": 1.0}, "4": {"cam_K": [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1], "depth_scale": 1.0}}"#,
        ),
        (
            "scene_gt_info.json",
            r#"{"3": [{"bbox_obj": [1, 2, 30, 40], "bbox_visib": [1, 2, 30, 40], "px_count_all": 900, "px_count_visib": 800, "visib_fract": 0.89}], "4": [{"bbox_obj": [5, 5, 10, 10], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 100, "px_count_visib": 0, "visib_fract": 0.0}]}"#,
        ),
    ];
    // Seeds tag which file they are, so that each input rewrites one of them.
    let seeds: Vec<Vec<u8>> = files
        .iter()
        .enumerate()
        .map(|(i, (_, t))| {
            let mut v = vec![b'0' + i as u8];
            v.extend(t.as_bytes());
            v
        })
        .collect();
    let d = dir.clone();
    fuzz("BOP scene JSON", seeds, INPUTS_PER_TARGET, move |b| {
        let which = b.first().map_or(0, |c| c.wrapping_sub(b'0') as usize) % 3;
        for (i, (name, text)) in files.iter().enumerate() {
            let body: &[u8] = if i == which {
                b.get(1..).unwrap_or(&[])
            } else {
                text.as_bytes()
            };
            std::fs::write(d.join(name), body).unwrap();
        }
        let _ = dpvl_data::Scene::open(&d);
    });
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn the_pnp_json_reader_never_panics_or_hangs() {
    let seed = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/examples/pnp.json"
    ))
    .unwrap();
    // Compact the seed so that edits land on numbers more often than on whitespace.
    let value: serde_json::Value = serde_json::from_slice(&seed).unwrap();
    let compact = serde_json::to_vec(&value).unwrap();
    let mut weighted = value.clone();
    let n = weighted["points_3d"].as_array().unwrap().len();
    weighted["weights"] = serde_json::json!(vec![[1.0, 0.0, 0.0, 1.0]; n]);
    fuzz(
        "pnp JSON",
        vec![compact, serde_json::to_vec(&weighted).unwrap()],
        INPUTS_PER_TARGET,
        |b| {
            let text = String::from_utf8_lossy(b);
            let _ = dpvl::commands::pnp::pnp_json(&text, true);
            let _ = dpvl::commands::pnp::pnp_json(&text, false);
        },
    );
}
