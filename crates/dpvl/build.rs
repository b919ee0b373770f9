//! The same link settings as dpvl-net's (an rpath to libtorch, libtorch_cuda kept): link
//! arguments of a dependency's build script do not reach this crate's binaries.
include!("../dpvl-net/link_libtorch.rs");

fn main() {
    link_libtorch();
}
