// torch-sys links libtorch but leaves the binaries no way to find it at run time: add an
// rpath to the libtorch of LIBTORCH (.cargo/config.toml points it at the project's .venv),
// and keep libtorch_cuda linked even though no symbol of it is used directly, so that CUDA
// works where the machine has it. Shared by the build scripts of dpvl-net and dpvl, since a
// dependency's link arguments do not reach another crate's binaries.

/// The libtorch root (LIBTORCH, canonical), after printing the link settings.
fn link_libtorch() -> std::path::PathBuf {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let dir = std::env::var("LIBTORCH").unwrap_or_else(|_| {
        panic!("LIBTORCH is not set: .cargo/config.toml points it at .venv/torch (run scripts/setup.sh)")
    });
    let root = std::path::Path::new(&dir);
    let root = root.canonicalize().unwrap_or_else(|_| root.to_path_buf());
    let lib = root.join("lib");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch,--as-needed");
    root
}
