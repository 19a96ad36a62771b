//! The object-centric pipeline on synthetic scenes written in the NOCS layout: the virtual crop
//! camera keeps the geometry exact (NOCS → cropped depth Umeyama gives the pose), backgrounds
//! are zeroed (or kept), views group by instance, samples are deterministic by seed and epoch, the
//! prefetching loader keeps the order, bad files stop the run or are skipped and counted, and
//! the batcher produces the model's tensors with the cameras of the views.

use std::sync::Arc;

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::Device;
use nalgebra::Vector3;
use opt_data::crop::{Augmentations, Background, CropConfig, crop_object, crop_point};
use opt_data::formats::{NocsDataset, NocsSource};
use opt_data::pipeline::{
    BadDataPolicy, FrameSource, MultiViewDataset, OptPoseBatcher, Prefetcher, group_consecutive,
};
use opt_data::synth::{SynthConfig, generate_sample, write_nocs_scene};
use opt_geometry::{ImageSize, geodesic_angle, umeyama_sim3};

fn synthetic_root(
    scenes: usize,
    views: usize,
) -> (tempfile::TempDir, Vec<opt_data::synth::MultiViewSample>) {
    let config = SynthConfig {
        size: ImageSize::new(120, 160),
        views,
        distractors: 1,
        ..SynthConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let samples: Vec<_> = (0..scenes)
        .map(|s| generate_sample(&config, 100 + s as u64))
        .collect();
    for (i, s) in samples.iter().enumerate() {
        write_nocs_scene(dir.path(), "train", i, s).unwrap();
    }
    (dir, samples)
}

#[test]
fn crops_keep_the_geometry_and_zero_the_background() {
    let (dir, _) = synthetic_root(1, 1);
    let ds = NocsDataset::open(dir.path(), NocsSource::Synthetic, "train").unwrap();
    let frame = ds.load(&ds.frames()[0]).unwrap();
    let object = &frame.objects[0];
    let crop = crop_object(
        &frame,
        object,
        &CropConfig {
            size: 112,
            ..CropConfig::default()
        },
    )
    .unwrap();
    assert_eq!(crop.rgb.len(), 112 * 112 * 3);
    for (i, m) in crop.mask.iter().enumerate() {
        if !m {
            assert_eq!(&crop.rgb[i * 3..i * 3 + 3], &[0.0, 0.0, 0.0]);
        }
    }
    let nocs = crop.nocs.as_ref().unwrap();
    let (src, dst): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) = crop
        .valid_pixels()
        .into_iter()
        .map(|i| {
            (
                Vector3::new(nocs[i][0] as f64, nocs[i][1] as f64, nocs[i][2] as f64),
                crop_point(&crop, i),
            )
        })
        .unzip();
    assert!(src.len() > 200, "{} object pixels", src.len());
    let fit = umeyama_sim3(&src, &dst, None).unwrap();
    let rot = geodesic_angle(&fit.rotation, &object.rotation).to_degrees();
    let t = (fit.translation - object.translation).norm();
    assert!(rot < 2.0 && t < 0.005, "crop geometry: {rot}°, {t} m");
    assert!((fit.scale / object.nocs_scale - 1.0).abs() < 0.02);
}

#[test]
fn a_kept_background_is_the_rendered_colour_and_the_padding_widens_the_window() {
    let (dir, _) = synthetic_root(1, 1);
    let ds = NocsDataset::open(dir.path(), NocsSource::Synthetic, "train").unwrap();
    let frame = ds.load(&ds.frames()[0]).unwrap();
    let object = &frame.objects[0];
    let crop_with = |background, padding| {
        let config = CropConfig {
            size: 56,
            padding,
            background,
        };
        crop_object(&frame, object, &config).unwrap()
    };
    let masked = crop_with(Background::Masked, 0.2);
    let kept = crop_with(Background::Kept, 0.2);
    assert_eq!(
        (masked.background, kept.background),
        (Background::Masked, Background::Kept)
    );
    // The same pixels on the object, and the background's colours only where kept.
    let mut lit_background = 0;
    for (i, &m) in kept.mask.iter().enumerate() {
        let (a, b) = (&masked.rgb[i * 3..i * 3 + 3], &kept.rgb[i * 3..i * 3 + 3]);
        if m {
            assert_eq!(a, b);
        } else {
            assert_eq!(a, &[0.0; 3]);
            lit_background += usize::from(b.iter().any(|c| *c > 0.0));
        }
    }
    let background = kept.mask.iter().filter(|m| !**m).count();
    assert!(
        lit_background * 2 > background,
        "{lit_background} of {background} background pixels have a colour"
    );
    assert_eq!(
        masked.depth, kept.depth,
        "the depth is the sensor's either way"
    );
    // Twice the window side at padding 1.4 against 0.2: the object covers a quarter as many pixels.
    let wide = crop_with(Background::Kept, 1.4);
    assert!((wide.window[2] / kept.window[2] - 2.0).abs() < 1e-9);
    let count = |c: &opt_data::crop::ObjectCrop| c.mask.iter().filter(|m| **m).count() as f64;
    let ratio = count(&wide) / count(&kept);
    assert!((0.15..0.35).contains(&ratio), "object pixels {ratio}x");
}

#[test]
fn views_group_by_instance_and_samples_are_deterministic() {
    let (dir, _) = synthetic_root(2, 3);
    let ds = Arc::new(NocsDataset::open(dir.path(), NocsSource::Synthetic, "train").unwrap());
    let groups = group_consecutive(ds.as_ref(), 3).unwrap();
    assert!(groups.len() >= 2, "at least the target of each scene");
    for g in &groups {
        assert_eq!(g.frames.len(), 3);
        let scene = ds.scene(g.frames[0]);
        assert!(g.frames.iter().all(|f| ds.scene(*f) == scene));
    }
    let set = MultiViewDataset::new(
        ds.clone(),
        groups,
        CropConfig {
            size: 56,
            ..CropConfig::default()
        },
        32,
        Some(Augmentations::default()),
        7,
    );
    let a = set.get(0, 0).unwrap();
    assert_eq!(
        a,
        set.get(0, 0).unwrap(),
        "same index and epoch, same sample"
    );
    assert_ne!(
        a.choose,
        set.get(0, 1).unwrap().choose,
        "another epoch draws other pixels"
    );
    for (view, pix) in a.views.iter().zip(&a.choose) {
        assert!(
            pix.iter().all(|p| view.mask[*p]),
            "pixels come from the mask"
        );
    }

    let set = Arc::new(set);
    let order: Vec<usize> = (0..set.len()).rev().collect();
    let sequential: Vec<_> = order.iter().map(|i| set.get(*i, 3).unwrap()).collect();
    let loaded: Vec<_> = Prefetcher::new(set.clone(), order, 3, 3, 2, BadDataPolicy::FailFast)
        .map(|r| r.unwrap())
        .collect();
    assert_eq!(loaded, sequential, "the prefetcher keeps the order");

    let batch = OptPoseBatcher.batch(loaded[..2].to_vec(), &Device::flex());
    assert_eq!(batch.images.dims(), [2, 3, 3, 56, 56]);
    assert_eq!(batch.choose.dims(), [2, 3, 32]);
    assert_eq!(batch.seq_ids.len(), 6);
    assert!(batch.nocs.is_some());
    let ext = batch.extrinsics.into_data().try_to_vec::<f32>().unwrap();
    let identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    for (a, b) in ext[..12].iter().zip(identity) {
        assert!((a - b).abs() < 1e-5, "view 0 is the reference camera");
    }
}

#[test]
fn bad_frames_stop_the_run_or_are_skipped_and_counted() {
    let (dir, _) = synthetic_root(2, 2);
    let bad = dir.path().join("train/scene_1/0001_depth.png");
    std::fs::write(&bad, b"not a png").unwrap();
    let ds = Arc::new(NocsDataset::open(dir.path(), NocsSource::Synthetic, "train").unwrap());
    // Grouping reads only the meta files, which are intact.
    let groups = group_consecutive(ds.as_ref(), 2).unwrap();
    let set = Arc::new(MultiViewDataset::new(
        ds,
        groups,
        CropConfig {
            size: 28,
            ..CropConfig::default()
        },
        8,
        None,
        1,
    ));
    let order: Vec<usize> = (0..set.len()).collect();
    let fail: Vec<_> =
        Prefetcher::new(set.clone(), order.clone(), 0, 2, 2, BadDataPolicy::FailFast).collect();
    let err = fail
        .iter()
        .find_map(|r| r.as_ref().err())
        .expect("an error");
    assert!(err.to_string().contains("0001_depth.png"), "{err}");
    let mut skip = Prefetcher::new(set, order.clone(), 0, 2, 2, BadDataPolicy::Skip);
    let ok = skip.by_ref().filter(|r| r.is_ok()).count();
    let report = skip.report().clone();
    assert_eq!(ok + report.skipped.len(), order.len());
    assert!(!report.skipped.is_empty() && report.skipped[0].contains("0001_depth.png"));
}
