//! The batched weighted Umeyama fit on the host.

use std::time::Instant;

use anyhow::{Result, ensure};
use clap::Args;
use nalgebra::Vector3;
use opt_geometry::{Sim3, rotation::matrix_from_axis_angle, umeyama_batched};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Args, Debug)]
pub struct UmeyamaArgs {
    /// Independent fits.
    #[arg(long, default_value_t = 10_000)]
    fits: usize,
    /// Points per fit.
    #[arg(long, default_value_t = 1024)]
    points: usize,
}

pub(super) fn umeyama(args: UmeyamaArgs) -> Result<()> {
    ensure!(
        args.fits > 0 && args.points >= 3,
        "need --fits ≥ 1 and --points ≥ 3"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut source = Vec::with_capacity(args.fits * args.points * 3);
    let mut target = Vec::with_capacity(args.fits * args.points * 3);
    let mut weights = Vec::with_capacity(args.fits * args.points);
    let mut truths = Vec::with_capacity(args.fits);
    for _ in 0..args.fits {
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let truth = Sim3::new(
            matrix_from_axis_angle(&axis),
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(0.5..2.0),
            ),
            rng.random_range(0.1..3.0),
        );
        for _ in 0..args.points {
            let p = Vector3::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
            );
            let q = truth.apply(&p);
            source.extend(p.iter().map(|v| *v as f32));
            target.extend(q.iter().map(|v| *v as f32));
            weights.push(rng.random_range(0.5f32..1.5));
        }
        truths.push(truth);
    }
    let start = Instant::now();
    let fits = umeyama_batched(&source, &target, Some(&weights), args.points, true)?;
    let elapsed = start.elapsed().as_secs_f64();
    let mut worst = 0.0f64;
    for (fit, truth) in fits.iter().zip(&truths) {
        let fit = fit
            .as_ref()
            .map_err(|e| anyhow::anyhow!("a benchmark fit failed: {e}"))?;
        worst =
            worst.max(opt_geometry::geodesic_angle(&fit.rotation, &truth.rotation).to_degrees());
    }
    println!(
        "umeyama sim3: {} fits x {} points in {:.1} ms ({:.2} µs/fit, {} threads), worst rotation error {:.2e} deg",
        args.fits,
        args.points,
        elapsed * 1e3,
        elapsed * 1e6 / args.fits as f64,
        std::thread::available_parallelism().map_or(1, |t| t.get()),
        worst
    );
    Ok(())
}

/// A rotation about a random axis by an angle drawn from `[0, max_angle)` radians.
pub(super) fn random_rotation(rng: &mut ChaCha8Rng, max_angle: f64) -> nalgebra::Matrix3<f64> {
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    )
    .normalize();
    matrix_from_axis_angle(&(axis * rng.random_range(0.0..max_angle)))
}
