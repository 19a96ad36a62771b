//! Stopping a run on a signal: SIGTERM, SIGINT and `run.save_on_signal` (SIGUSR1 by default)
//! ask the [`crate::Trainer`] to finish its step, write a checkpoint and return
//! [`crate::TrainError::Stopped`]; a second signal ends the process at once
//! (docs/training.md, "Preemption").
//!
//! The handler only records the signal (an atomic store, async-signal-safe); the trainer polls
//! [`requested`] between steps. A library user who never calls [`install`] gets the default
//! behaviour of each signal.

use std::sync::atomic::{AtomicI32, Ordering};

use crate::config::SaveSignal;
use crate::error::TrainError;

/// The exit code of a run stopped by a signal after writing its checkpoint (EX_TEMPFAIL: run the
/// same command again, with `--resume`, to continue).
pub const EXIT_STOPPED: i32 = 75;

/// The first signal received since [`install`] (0: none).
static REQUESTED: AtomicI32 = AtomicI32::new(0);

/// What the handler writes to stderr on the first signal (`write(2)` is async-signal-safe).
const NOTICE: &[u8] = b"\nopt: stop requested: the run finishes this step, writes a checkpoint \
and exits (send the signal again to exit at once, without a checkpoint)\n";

extern "C" fn on_signal(signal: libc::c_int) {
    if REQUESTED
        .compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst)
        .is_err()
    {
        // SAFETY: `_exit` is async-signal-safe; the second signal asks for exactly this.
        unsafe { libc::_exit(128 + signal) };
    }
    // SAFETY: `write` on fd 2 with a static buffer is async-signal-safe; a short write only
    // loses the notice.
    unsafe {
        libc::write(2, NOTICE.as_ptr().cast(), NOTICE.len());
    }
}

/// The signal numbers a run stops on: SIGTERM, SIGINT and `extra`.
pub fn stop_signals(extra: SaveSignal) -> Vec<libc::c_int> {
    let mut signals = vec![libc::SIGTERM, libc::SIGINT];
    signals.extend(match extra {
        SaveSignal::Usr1 => Some(libc::SIGUSR1),
        SaveSignal::Usr2 => Some(libc::SIGUSR2),
        SaveSignal::Hup => Some(libc::SIGHUP),
        SaveSignal::Xcpu => Some(libc::SIGXCPU),
        SaveSignal::None => None,
    });
    signals
}

/// Installs the stop handler for SIGTERM, SIGINT and `extra` (the process's, once per run), and
/// ignores SIGXFSZ, so that a write past a file-size limit (`ulimit -f`) fails as an error naming
/// the file — the checkpoint's temporary folder removed — instead of killing the run.
pub fn install(extra: SaveSignal) -> Result<(), TrainError> {
    // SAFETY: setting a signal's disposition to "ignore" has no handler to be unsafe.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    for signal in stop_signals(extra) {
        // SAFETY: a zeroed sigaction with a handler of the right signature, SA_RESTART so that
        // reads and writes interrupted by the signal resume instead of failing with EINTR.
        let result = unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as *const () as libc::sighandler_t;
            action.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut())
        };
        if result != 0 {
            return Err(TrainError::Setup(format!(
                "cannot install the handler of signal {} ({}): {}",
                signal,
                signal_name(signal),
                std::io::Error::last_os_error()
            )));
        }
    }
    Ok(())
}

/// The signal received since [`install`], if any.
pub fn requested() -> Option<libc::c_int> {
    match REQUESTED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// The usual name of a signal number (`SIGTERM`).
pub fn signal_name(signal: libc::c_int) -> String {
    match signal {
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGINT => "SIGINT".into(),
        libc::SIGUSR1 => "SIGUSR1".into(),
        libc::SIGUSR2 => "SIGUSR2".into(),
        libc::SIGHUP => "SIGHUP".into(),
        libc::SIGXCPU => "SIGXCPU".into(),
        s => format!("signal {s}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stop_signals_are_term_int_and_the_chosen_one() {
        assert_eq!(
            stop_signals(SaveSignal::Usr1),
            [libc::SIGTERM, libc::SIGINT, libc::SIGUSR1]
        );
        assert_eq!(
            stop_signals(SaveSignal::None),
            [libc::SIGTERM, libc::SIGINT]
        );
        assert_eq!(signal_name(libc::SIGUSR2), "SIGUSR2");
        assert_eq!(signal_name(libc::SIGTERM), "SIGTERM");
    }
}
