//! The data, geometry and loss layers agree: on prepared synthetic snippets, the loss
//! with the ground-truth depth and poses is far below the loss with wrong ones.

mod common;

use burn::tensor::{DType, Device, Tensor, TensorData};
use indoor_geonet::data::{Loader, LoaderConfig, SnippetDataset};
use indoor_geonet::infer::SnippetBatch;
use indoor_geonet::loss::{LossConfig, ScaleBatch, total_loss};
use indoor_geonet::train::intrinsics_at_scale;

#[test]
fn ground_truth_geometry_minimises_the_photometric_loss() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 40);
    let set = SnippetDataset::open(&data, "train", Some(3)).unwrap();
    let loader = Loader::new(set, LoaderConfig::new(4)).unwrap();
    let dev = Device::flex();
    let mut checked = 0;
    for batch in loader.epoch(0).take(6) {
        let batch = batch.unwrap();
        let (b, n, h, w) = (batch.batch_size, batch.snippet_len, batch.height, batch.width);
        let tb = SnippetBatch::from_host(&batch.frames, [b, n, 3, h, w], &batch.intrinsics, batch.depth_m.as_deref(), &dev);
        let gt = tb.depth_gt.clone().unwrap();
        // Disparity from the ground truth (holes: a far plane).
        let disps: Vec<Tensor<4>> = gt.iter().map(|d| d.clone().clamp_min(1e-3).recip().clamp(0.01, 10.0)).collect();
        let pose_of = |i: usize| {
            let m: Vec<f64> = (0..b).flat_map(|s| batch.src_from_ref(s).unwrap()[i].transpose().as_slice().to_vec()).collect();
            Tensor::<3>::from_data(TensorData::new(m, [b, 4, 4]), (&dev, DType::F32))
        };
        let true_poses: Vec<_> = (0..n - 1).map(pose_of).collect();
        let identity: Vec<_> = (0..n - 1)
            .map(|_| {
                Tensor::<3>::from_data(
                    TensorData::new([1f32, 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.].repeat(b), [b, 4, 4]),
                    &dev,
                )
            })
            .collect();
        let scale =
            ScaleBatch { frames: tb.frames.clone(), disps, intrinsics: intrinsics_at_scale(tb.intrinsics.clone(), 0), depth_gt: None };
        let config = LossConfig::default();
        let good = total_loss(std::slice::from_ref(&scale), &true_poses, &config).photometric.into_scalar::<f64>();
        let bad = total_loss(std::slice::from_ref(&scale), &identity, &config).photometric.into_scalar::<f64>();
        assert!(good < 0.5 * bad, "batch {:?}: photometric {good} with the true poses, {bad} with identity", batch.ids);
        assert!(good < 0.25, "batch {:?}: photometric {good} with the true geometry", batch.ids);
        checked += 1;
    }
    assert!(checked > 0);
}
