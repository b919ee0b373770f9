//! Ctrl-C (SIGINT) and SIGTERM during training: the run finishes the step it is in, saves a
//! checkpoint of it, and only then does the process end by the signal, so that stopping a long
//! run by hand loses nothing and `--resume` goes on from the very step it stopped at. Outside
//! training, and at a second signal, the process ends at once, as it would without any handler:
//! the other stages (synthesis, evaluation) keep their work by writing files whole and by
//! journalling.
//!
//! The process still ends *by the signal* (not with an exit status of its own), because that is
//! what a shell and a job scheduler read: a shell loop over runs stops at Ctrl-C instead of
//! starting the next one, and SIGTERM reads as SIGTERM.
//!
//! SIGHUP is left alone, so that `nohup` keeps a run going after its terminal closes.

use anyhow::{Context, Result};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

/// The signals that stop a run gracefully.
const SIGNALS: [i32; 2] = [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM];

/// The process's signal handlers, installed once by `main` and lent to the commands that train.
pub struct Interrupt {
    /// While a run trains: whether a signal has asked it to stop. Outside training it stays
    /// set, which makes the next signal end the process at once.
    flag: Arc<AtomicBool>,
    /// The last signal that came, to end the process by it once the run is saved.
    signal: Arc<AtomicUsize>,
}

impl Interrupt {
    /// Installs the handlers. Each signal runs its actions in order: the first takes the
    /// signal's default action (the process ends, killed by it) if the flag is already set
    /// (outside training, or a second signal); the others set the flag and note the signal.
    pub fn install() -> Result<Interrupt> {
        let flag = Arc::new(AtomicBool::new(true));
        let signal = Arc::new(AtomicUsize::new(0));
        for s in SIGNALS {
            signal_hook::flag::register_conditional_default(s, flag.clone())
                .and_then(|_| signal_hook::flag::register(s, flag.clone()))
                .and_then(|_| signal_hook::flag::register_usize(s, signal.clone(), s as usize))
                .with_context(|| format!("cannot install a handler for signal {s}"))?;
        }
        Ok(Interrupt { flag, signal })
    }

    /// Runs `train` with the flag that a run polls after each step
    /// (`dpvl_net::train::RunOptions::stop`): from here on, the first signal asks the run to
    /// stop (a run stopped before its end fails with `dpvl_net::train::Interrupted`). A signal
    /// that came too late for the run to see (in its last step, or while it saved) ends the
    /// process once `train` has returned, with everything saved, instead of being lost.
    /// `on_stop` leads the message of a stopped run: what stopped, and how to go on.
    pub fn while_training<T>(
        &self,
        on_stop: &'static str,
        train: impl FnOnce(Arc<AtomicBool>) -> Result<T>,
    ) -> Result<T> {
        self.flag.store(false, Ordering::SeqCst);
        let out = train(self.flag.clone());
        let signalled = self.flag.swap(true, Ordering::SeqCst);
        match out {
            Ok(_) if signalled => self.end_process(
                "dpvl: stopped by a signal as the training ended; every step is saved",
            ),
            Err(e) if e.is::<dpvl_net::train::Interrupted>() => Err(e.context(on_stop)),
            other => other,
        }
    }

    /// Prints `message` and ends the process by the signal that came, as its default action
    /// would have (with the status a shell gives it, should raising it fail).
    pub fn end_process(&self, message: &str) -> ! {
        eprintln!("{message}");
        let s = match self.signal.load(Ordering::SeqCst) as i32 {
            0 => signal_hook::consts::SIGINT,
            s => s,
        };
        let _ = signal_hook::low_level::emulate_default_handler(s);
        std::process::exit(128 + s)
    }
}
