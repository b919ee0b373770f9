//! Ctrl-C (SIGINT) and SIGTERM during training: the run finishes the step it is in, saves a
//! checkpoint of it and ends (exit status [`EXIT_STATUS`]), so that stopping a long run by hand loses
//! nothing and `--resume` goes on from the very step it stopped at. Outside training, and at a
//! second signal, the process ends at once, as it would without any handler: the other stages
//! (synthesis, evaluation) keep their work by writing files whole and journalling.
//!
//! SIGHUP is left alone, so that `nohup` keeps a run going after its terminal closes.

use anyhow::{Context, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The exit status of a run stopped by a signal (128 + SIGINT, as a shell reports Ctrl-C).
pub const EXIT_STATUS: i32 = 130;

/// The process's signal handlers, installed once by `main` and lent to the commands that train.
pub struct Interrupt {
    /// While a run trains: whether a signal has asked it to stop. Outside training it stays
    /// set, which makes the next signal end the process at once.
    flag: Arc<AtomicBool>,
}

impl Interrupt {
    /// Installs the handlers. Each signal runs two actions in order: the first takes the
    /// signal's default action (the process ends, killed by it) if the flag is already set
    /// (outside training, or a second signal), the second sets it.
    pub fn install() -> Result<Interrupt> {
        let flag = Arc::new(AtomicBool::new(true));
        for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register_conditional_default(signal, flag.clone())
                .and_then(|_| signal_hook::flag::register(signal, flag.clone()))
                .with_context(|| format!("cannot install a handler for signal {signal}"))?;
        }
        Ok(Interrupt { flag })
    }

    /// Runs `train` with the flag that a run polls after each step
    /// (`dpvl_net::train::RunOptions::stop`): during it, the first signal asks the run to stop.
    pub fn while_training<T>(&self, train: impl FnOnce(Arc<AtomicBool>) -> T) -> T {
        self.flag.store(false, Ordering::SeqCst);
        let out = train(self.flag.clone());
        self.flag.store(true, Ordering::SeqCst);
        out
    }
}
