//! Wall-time spans of a training step's parts (the backbone, the point encoder, the losses, the
//! backward, ...), for `opt bench train-step`'s breakdown. Off by default: a span is then only
//! the call it wraps. Switched on, each span waits for the device before and after (so an
//! asynchronous GPU backend's queued work is charged to the span that queued it) and adds its
//! seconds to a process-wide total per name.
//!
//! Spans may nest; a nested span's time is also in its parent's.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::tensor::Device;

static ENABLED: AtomicBool = AtomicBool::new(false);

/// Per name: total seconds and calls, in order of first appearance.
static TOTALS: Mutex<Vec<(&'static str, f64, u64)>> = Mutex::new(Vec::new());

/// Switches the spans on or off (process-wide).
pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::SeqCst);
}

/// Whether spans are recorded.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// Runs `f`, charging its wall time to `name` when spans are on.
pub fn span<T>(name: &'static str, device: &Device, f: impl FnOnce() -> T) -> T {
    if !enabled() {
        return f();
    }
    wait(device);
    let start = Instant::now();
    let out = f();
    wait(device);
    let seconds = start.elapsed().as_secs_f64();
    let mut totals = TOTALS.lock().unwrap_or_else(|e| e.into_inner());
    match totals.iter_mut().find(|(n, _, _)| *n == name) {
        Some(entry) => {
            entry.1 += seconds;
            entry.2 += 1;
        }
        None => totals.push((name, seconds, 1)),
    }
    out
}

/// The totals so far, `(name, seconds, calls)` in order of first appearance, and a fresh start.
pub fn take() -> Vec<(&'static str, f64, u64)> {
    std::mem::take(&mut *TOTALS.lock().unwrap_or_else(|e| e.into_inner()))
}

/// Waits for the device's queued work; a device that cannot say is not waited for (the span
/// then measures what the host spent).
fn wait(device: &Device) {
    let _ = device.sync();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_add_up_per_name_only_when_enabled() {
        let device = Device::flex();
        // The only test of this binary that switches spans: nothing else records meanwhile.
        assert_eq!(span("off", &device, || 3), 3);
        assert!(take().is_empty(), "a span records nothing while off");
        enable(true);
        for _ in 0..2 {
            span("outer", &device, || {
                span("inner", &device, || {
                    std::thread::sleep(std::time::Duration::from_millis(5))
                })
            });
        }
        enable(false);
        let totals = take();
        let names: Vec<_> = totals.iter().map(|t| (t.0, t.2)).collect();
        // The inner span closes first, so it is recorded first.
        assert_eq!(names, [("inner", 2), ("outer", 2)]);
        assert!(
            totals[0].1 >= 0.010 && totals[1].1 >= totals[0].1,
            "{totals:?}"
        );
        assert!(take().is_empty(), "take starts afresh");
    }
}
