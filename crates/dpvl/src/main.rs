//! The `dpvl` binary: parses the command line and reports errors without a panic.

use clap::Parser;

fn main() {
    // libtorch's allocation failures reach us as panics, which the commands turn into errors
    // (dpvl_net::network::guard_memory); keep the default hook's backtrace for real bugs only.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if !dpvl_net::network::is_out_of_memory(msg) {
            default_hook(info);
        }
    }));
    let cli = dpvl::commands::Cli::parse();
    let interrupt = match dpvl::interrupt::Interrupt::install() {
        Ok(i) => i,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(1);
        }
    };
    // The commands guard their big allocations with a message of their own; this catches any
    // other one (a benchmark's, a batch moved to the GPU), which would otherwise end the process
    // silently, its panic message kept from the hook above.
    let result =
        dpvl_net::network::guard_memory("the command", || dpvl::commands::run(cli, &interrupt));
    if let Err(e) = result {
        // A run stopped on request is not a failure of it: say where it stands, and end by
        // the signal that stopped it.
        if e.is::<dpvl_net::train::Interrupted>() {
            interrupt.end_process(&format!("dpvl: {e:#}"));
        }
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
