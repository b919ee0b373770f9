//! Where the tests and benchmarks find the development data (`../shared/data` next to the
//! repository). The product never needs it: a user's clone has no `../shared`.

use std::path::PathBuf;

/// The shared LM-O development split, if present. Under CI (`CI` set) its absence is a
/// failure, so that a test cannot pass by silently skipping.
pub fn lmo_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/lmo");
    if dir.join("models/models_info.json").is_file() {
        return Some(dir);
    }
    if std::env::var_os("CI").is_some() {
        panic!(
            "CI is set but the shared LM-O data is missing at {}",
            dir.display()
        );
    }
    eprintln!("skipping: no shared LM-O data at {}", dir.display());
    None
}

/// Makes a named pipe at `path`, for the tests that a reader refuses one (opening a pipe
/// blocks until a writer comes, so a reader that took it would hang).
pub fn make_fifo(path: &std::path::Path) {
    let made = std::process::Command::new("mkfifo")
        .arg(path)
        .status()
        .unwrap_or_else(|e| panic!("cannot run mkfifo: {e}"));
    assert!(made.success(), "mkfifo {} failed", path.display());
}
