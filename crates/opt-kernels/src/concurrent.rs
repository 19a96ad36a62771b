//! Independent parts of a model run at the same time where that is exact and pays: on flex, two
//! branches that share no tensor (the object branch's visual features and its point encoder) go
//! to two threads of rayon's pool, so the many small ops Burn runs one at a time use both cores.
//! Each op computes the same values on any thread, and Burn's autodiff orders its tape by the
//! graph's structure (depth, then parents), not by which thread recorded an op, so the results
//! and the backward are identical to running the two in sequence. On the other backends the
//! device already runs the queued work in parallel: the two run in sequence.

use burn::tensor::Device;
use burn_dispatch::DispatchDevice;

/// `(a(), b())`, the two run concurrently on flex (`a` on the calling thread), in sequence
/// elsewhere. A panic in either is raised in the caller, as from a sequential call.
pub fn join<A, B, RA, RB>(device: &Device, a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    if matches!(
        device.clone().without_autodiff().as_dispatch(),
        DispatchDevice::Flex(_)
    ) {
        rayon::join(a, b)
    } else {
        let ra = a();
        (ra, b())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_results_come_back_in_order() {
        let device = Device::default();
        let (a, b) = join(&device, || 1 + 1, || "two");
        assert_eq!((a, b), (2, "two"));
    }

    #[test]
    fn a_panic_in_the_second_reaches_the_caller() {
        let device = Device::default();
        let r = std::panic::catch_unwind(|| join(&device, || 1, || -> i32 { panic!("b failed") }));
        assert!(r.is_err());
    }
}
