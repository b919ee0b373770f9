// torch-sys links libtorch but leaves the binaries no way to find it at run time: add an
// rpath to the libtorch of LIBTORCH (.cargo/config.toml points it at the project's .venv),
// and keep libtorch_cuda linked even though no symbol of it is used directly, so that CUDA
// works where the machine has it.
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        let lib = std::path::Path::new(&dir).join("lib");
        let lib = lib.canonicalize().unwrap_or(lib);
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch,--as-needed");
    }
}
