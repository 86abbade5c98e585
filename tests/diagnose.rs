//! The diagnostics of self-supervised learning at a small size: the loss landscape at
//! the recorded depth and poses, overfitting one snippet, and each half of the problem
//! learned with the other half given (see docs/diagnostics.md for the findings).

mod common;

use std::path::{Path, PathBuf};

use indoor_geonet::data::synth::{SceneKind, SynthConfig, SynthSequence};
use indoor_geonet::data::{Loader, LoaderConfig, PrepareConfig, SequenceReader, SnippetDataset, TumReader, prepare};
use indoor_geonet::diagnose::{
    FitData, FitOptions, FitTarget, default_variants, loss_landscape, pose_search_check, rotation_check, run_fit,
};
use indoor_geonet::geometry::PoseSearch;
use indoor_geonet::loss::LossConfig;
use indoor_geonet::model::EncoderKind;

/// A corridor and a room, `frames` frames each at 128x96, cut into 3-frame snippets at
/// 64x48 with `stride` frames between snippet frames.
fn dataset(dir: &Path, frames: usize, stride: usize) -> PathBuf {
    let mut readers: Vec<Box<dyn SequenceReader>> = Vec::new();
    for (i, scene) in [SceneKind::Corridor, SceneKind::Room].into_iter().enumerate() {
        let seq_dir = dir.join(format!("seq{i}"));
        let config = SynthConfig { frames, width: 128, height: 96, seed: i as u64 + 1, scene, samples: 1, ..Default::default() };
        SynthSequence::new(config).unwrap().write_tum(&seq_dir, false).unwrap();
        readers.push(Box::new(TumReader::open(&seq_dir, None).unwrap()));
    }
    let out = dir.join("prepared");
    let mut p = PrepareConfig::new(&out);
    (p.snippet_len, p.stride, p.height, p.width, p.val_fraction) = (3, stride, 48, 64, 0.2);
    prepare(&readers, &p).unwrap();
    out
}

fn fit_options(target: FitTarget, steps: u64) -> FitOptions {
    FitOptions { record_every: 10, ..FitOptions::new(target, steps) }
}

#[test]
fn the_recorded_depth_scores_lowest_in_the_loss_landscape() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 60, 6);
    let loader = Loader::new(SnippetDataset::open(&data, "train", None).unwrap(), LoaderConfig::in_order(4, None)).unwrap();
    let l = loss_landscape(&loader, &LossConfig::default(), &default_variants(64), 24, &burn::tensor::Device::flex()).unwrap();
    let obj = |label: &str| l.row(label).unwrap_or_else(|| panic!("no row {label}: {}", l.table())).objective;
    let gt = obj("ground truth");
    // With a baseline of 6 frames (0.2-0.4 m), a constant or wrongly scaled depth costs
    // clearly more than the recorded one, and no warp far more.
    for wrong in ["constant (median)", "ground truth x0.67", "ground truth x1.5"] {
        assert!(obj(wrong) > 1.1 * gt, "{wrong} is not clearly worse:\n{}", l.table());
    }
    assert!(obj("no warp (identity poses)") > 1.5 * gt, "{}", l.table());
    // A blurred depth costs about the same: the photometric error barely sees depth
    // edges at this size (the finding that limits what self-supervision can sharpen).
    let blurred = l.rows.iter().find(|r| r.depth.contains("blurred")).unwrap().objective;
    assert!(blurred < 1.1 * gt, "{}", l.table());
}

#[test]
fn one_snippet_overfits_and_each_half_learns_with_the_other_given() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 60, 6);
    // Overfitting one snippet. DepthNet alone, with the recorded poses: the photometric
    // error falls by far more than half (0.17-0.30 of its start over 18 seeds). Its
    // depth is not asserted: one snippet pins it in some seeds only (abs_rel below 0.8x
    // the constant's in 7 of 18, 0.83-0.91x in 5, 1.2-2.9x in 6; docs/diagnostics.md
    // item 33).
    let one = |target, lr, smoothness_weight| {
        let mut options = FitOptions { lr, ..fit_options(target, 200) };
        options.loss.smoothness_weight = smoothness_weight;
        run_fit(&data, EncoderKind::Tiny, &FitData::OneSnippet(3), &options, common::test_seed()).unwrap()
    };
    let r = one(FitTarget::DepthOnly, 1e-3, 0.5);
    assert!(r.photometric_ratio() < 0.35, "{}", r.summary());
    // Both networks can fit the snippet's images (at a larger step, with the demo's
    // lambda_D), but one snippet does
    // not pin the depth down: depth and motion trade off (docs/diagnostics.md), so only
    // the fit is asserted.
    let j = one(FitTarget::Joint, 1e-2, 0.05);
    assert!(j.photometric_ratio() < 0.7, "{}", j.summary());
    // DepthNet alone, with the recorded poses: better than a constant depth on held-out
    // snippets (the validation split is another stretch of each corridor). Measured over
    // 12 seeds: 0.62-0.96x the constant's abs_rel, where the untrained network and a
    // joint model stay at 1.00x; a weak signal at this size (item 33).
    let d =
        run_fit(&data, EncoderKind::Tiny, &FitData::TrainSplit(4), &fit_options(FitTarget::DepthOnly, 150), common::test_seed()).unwrap();
    assert!(d.abs_rel_ratio().unwrap() < 1.0, "{}", d.summary());
    assert!(d.records.iter().all(|r| r.grad_norms[2] == 0.0 && r.grad_norms[0] > 0.0), "{}", d.summary());
    // PoseNet alone, with the recorded depth: poses well below zero motion's error.
    let p =
        run_fit(&data, EncoderKind::Tiny, &FitData::TrainSplit(4), &fit_options(FitTarget::PoseOnly, 150), common::test_seed()).unwrap();
    let (ate, still) = (p.scores.ate_mean.unwrap(), p.scores.zero_motion_ate.unwrap());
    assert!(ate < 0.6 * still, "{}", p.summary());
    assert!(p.records.iter().all(|r| r.grad_norms[0] == 0.0 && r.grad_norms[1] == 0.0 && r.grad_norms[2] > 0.0), "{}", p.summary());
}

/// `diagnose rotation`: the rotation-only image alignment of weak rectification recovers
/// the synthetic cameras' turns better than assuming none, and rectifying with the
/// recorded rotations brings every neighbour closer to its reference.
#[test]
fn estimated_rotations_beat_zero_motion_and_rectification_removes_the_turns() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 40, 4);
    let check = rotation_check(&data, "train", 0).unwrap();
    eprint!("{}", check.summary());
    assert!(check.snippets > 10, "{check:?}");
    assert!(check.zero_motion_deg > 0.5, "the fixture's cameras barely turn: {check:?}");
    assert!(check.estimated_deg < 0.8 * check.zero_motion_deg, "{check:?}");
    assert!(check.rectified_recorded_l1 < check.no_warp_l1 && check.rectified_estimated_l1 < check.no_warp_l1, "{check:?}");
    // A split without poses is named in the error.
    let e = rotation_check(&dir.path().join("nowhere"), "train", 0).unwrap_err().to_string();
    assert!(e.contains("nowhere"), "{e}");
}

/// `diagnose pose-search`: the six pose parameters searched directly through the
/// recorded depth recover the synthetic cameras' motion (scored by the evaluation as a
/// model's poses: rotation error and ATE well below zero motion's, view synthesis at
/// least as good as the recorded poses'), and a pose-only fit whose PoseNet is refined
/// by the search scores as the search does, with PoseNet alone reported beside it.
#[test]
fn the_direct_pose_search_recovers_the_motion_and_refines_posenet() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 40, 4);
    let check = pose_search_check(&data, "train", 0, &PoseSearch::default()).unwrap();
    eprint!("{}", check.summary());
    let e = &check.scores;
    let (rot, still) = (e.rotation_error_deg.unwrap(), e.zero_motion_rotation_error_deg.unwrap());
    assert!(still > 0.5 && rot < 0.3 * still, "{}", check.summary());
    assert!(e.ate_mean.unwrap() < 0.3 * e.zero_motion_ate.unwrap(), "{}", check.summary());
    assert!(check.gap_closed().unwrap() > 0.8, "{}", check.summary());
    // A split without depth is refused, naming the snippet.
    let e = pose_search_check(&dir.path().join("nowhere"), "train", 0, &PoseSearch::default()).unwrap_err().to_string();
    assert!(e.contains("nowhere"), "{e}");
    // Pose-only, refined: the poses scored are the refined ones; PoseNet alone is kept.
    let options = FitOptions { pose_refine_iterations: 20, ..fit_options(FitTarget::PoseOnly, 40) };
    let p = run_fit(&data, EncoderKind::Tiny, &FitData::TrainSplit(4), &options, common::test_seed()).unwrap();
    let (rot, still) = (p.scores.rotation_error_deg.unwrap(), p.scores.zero_motion_rotation_error_deg.unwrap());
    assert!(rot < 0.3 * still, "{}", p.summary());
    let alone = p.posenet_alone.as_ref().expect("PoseNet alone is scored beside the refined poses");
    assert!(alone.rotation_error_deg.unwrap() > rot, "{}", p.summary());
    assert!(p.train_scores.is_some() && p.posenet_alone_train.is_some(), "{}", p.summary());
    // DepthNet is not trained (pose-only); PoseNet learns (its translation from the
    // photometric loss, its rotation from the teacher term).
    assert!(p.records.iter().all(|r| r.grad_norms[0] == 0.0 && r.grad_norms[2] > 0.0), "{}", p.summary());
}

/// `diagnose fit`'s optimiser and augmentation options reach the optimiser and the
/// loader: a huge Adam epsilon stalls the fit of one snippet that the default's fits, a
/// warm-up over every step fits less of it, and augmenting changes the training batches.
#[test]
fn fit_options_reach_the_optimiser_and_the_loader() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 40, 4);
    let one = |options: FitOptions| run_fit(&data, EncoderKind::Tiny, &FitData::OneSnippet(3), &options, common::test_seed()).unwrap();
    let fast = FitOptions { lr: 1e-2, ..fit_options(FitTarget::PoseOnly, 40) };
    let base = one(fast.clone());
    let stalled = one(FitOptions { adam_epsilon: 1e3, ..fast.clone() });
    let warm = one(FitOptions { warmup_steps: 40, ..fast });
    // Measured over seeds 0-7: 0.956-0.970, 0.99999-1.00003 and 0.967-0.984 (each
    // seed's warm-up above its base).
    assert!(base.photometric_ratio() < 0.99, "{}", base.summary());
    assert!(stalled.photometric_ratio() > 0.999, "{}", stalled.summary());
    assert!(warm.photometric_ratio() > base.photometric_ratio(), "{} {}", warm.summary(), base.summary());
    let split = |options: FitOptions| run_fit(&data, EncoderKind::Tiny, &FitData::TrainSplit(4), &options, common::test_seed()).unwrap();
    let plain = split(fit_options(FitTarget::PoseOnly, 3));
    let augment = Some(indoor_geonet::data::Augmentation::default());
    let augmented = split(FitOptions { augment, ..fit_options(FitTarget::PoseOnly, 3) });
    assert_ne!(plain.records[0].photometric, augmented.records[0].photometric);
    assert!(augmented.records.iter().all(|r| r.photometric.is_finite()));
}

/// `diagnose fit --save` writes the fitted model and `init_from` starts a fit from it:
/// at a learning rate of 0 the learned weights come back unchanged, its first step's
/// loss is the fitted model's (below a fresh model's), and a checkpoint of another
/// architecture is refused.
#[test]
fn a_fitted_model_is_saved_and_a_fit_starts_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 40, 4);
    let one = |options: FitOptions| run_fit(&data, EncoderKind::Tiny, &FitData::OneSnippet(3), &options, common::test_seed()).unwrap();
    let (fitted, again) = (dir.path().join("fitted.safetensors"), dir.path().join("again.safetensors"));
    let first = one(FitOptions { lr: 1e-2, save: Some(fitted.clone()), ..fit_options(FitTarget::PoseOnly, 30) });
    let resumed =
        one(FitOptions { lr: 0.0, init_from: Some(fitted.clone()), save: Some(again.clone()), ..fit_options(FitTarget::PoseOnly, 1) });
    assert!(common::learned_tensors(&fitted) == common::learned_tensors(&again), "the learned weights changed at learning rate 0");
    // It starts where the first fit ended, not where a fresh model starts.
    let (fresh_loss, end_loss) = (first.records[0].photometric, first.records.last().unwrap().photometric);
    let start_loss = resumed.records[0].photometric;
    assert!(
        (start_loss - end_loss).abs() < 0.5 * (fresh_loss - end_loss).abs(),
        "started at {start_loss}; the first fit went from {fresh_loss} to {end_loss}"
    );
    // Another architecture (5-frame snippets) is refused, naming the file.
    let mut five = indoor_geonet::model::ModelConfig::new(EncoderKind::Tiny);
    (five.snippet_len, five.height, five.width) = (5, 48, 64);
    let other = dir.path().join("five.safetensors");
    let meta = indoor_geonet::model::CheckpointMeta::new(five.clone(), "init", 0);
    let (model, draws) = five.init_seeded(&burn::tensor::Device::flex(), 0);
    draws.finish(&model);
    indoor_geonet::model::save_checkpoint(&other, &model, &meta).unwrap();
    let e = run_fit(
        &data,
        EncoderKind::Tiny,
        &FitData::OneSnippet(3),
        &FitOptions { init_from: Some(other), ..fit_options(FitTarget::PoseOnly, 1) },
        common::test_seed(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("five.safetensors"), "{e}");
}
