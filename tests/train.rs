//! End-to-end training tests on tiny synthetic datasets.

mod common;

use burn::module::Module;
use burn::tensor::Device;
use indoor_geonet::data::{Loader, LoaderConfig, SnippetDataset};
use indoor_geonet::infer::{SnippetBatch, predict};
use indoor_geonet::model::load_checkpoint;
use indoor_geonet::train::{TrainInvocation, TrainMode, Validation, train, validate};

use common::{fast_config, tiny_dataset};

fn val_loader(data: &std::path::Path) -> Loader {
    let set = SnippetDataset::open(data, "val", Some(3)).unwrap();
    let mut c = LoaderConfig::new(4);
    c.shuffle = false;
    c.drop_last = false;
    Loader::new(set, c).unwrap()
}

/// Validation of a checkpoint (or of an untrained model with `None`).
fn validation_of(path: Option<&std::path::Path>, config: &indoor_geonet::train::TrainConfig) -> Validation {
    let dev = Device::flex();
    // An untrained model's weights are drawn during the validation, under the lock that
    // keeps them its seed's while other tests train (`ModelConfig::init_seeded`).
    let (model, _draws) = match path {
        Some(p) => (load_checkpoint(p, &dev, None).unwrap().0, None),
        None => {
            let (model, draws) = config.model.model_config().init_seeded(&dev, config.seed);
            (model, Some(draws))
        }
    };
    validate(
        &model.valid(),
        &val_loader(&config.data),
        &config.effective_loss(),
        &dev,
        0,
        None,
        &indoor_geonet::eval::DepthEvalOptions::default(),
    )
    .unwrap()
}

/// median(gt) / median(pred) of the reference frames of the validation split.
fn median_ratio(path: &std::path::Path, data: &std::path::Path) -> f64 {
    let dev = Device::flex();
    let model = load_checkpoint(path, &dev, None).unwrap().0.valid();
    let (mut preds, mut gts) = (Vec::new(), Vec::new());
    for batch in val_loader(data).epoch(0) {
        let batch = batch.unwrap();
        let (b, n, h, w) = (batch.batch_size, batch.snippet_len, batch.height, batch.width);
        let tb = SnippetBatch::from_host(&batch.frames, [b, n, 3, h, w], &batch.intrinsics, None, &dev);
        let p = predict(&model, &tb.frames);
        let depth: Vec<f32> = p.disps[0][n / 2].clone().recip().into_data().try_into_vec_as::<f32>().unwrap();
        let gt = batch.depth_m.as_ref().unwrap();
        for s in 0..b {
            for i in 0..h * w {
                let g = gt[(s * n + n / 2) * h * w + i];
                if g > 0.0 {
                    gts.push(g as f64);
                    preds.push(depth[s * h * w + i] as f64);
                }
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    median(&mut gts) / median(&mut preds)
}

#[test]
fn unsupervised_then_weakly_supervised_training() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path(), 80);

    // Unsupervised: the photometric error falls below the untrained network's (measured
    // over seeds 0-7: 0.58-0.94 of it after 60 steps).
    let unsup = fast_config(&data, &dir.path().join("unsup"), 60);
    let untrained = validation_of(None, &unsup);
    let out = train(&unsup, &TrainInvocation::default()).unwrap();
    let trained = validation_of(Some(&out.model_path), &unsup);
    assert_eq!(out.steps, 60);
    assert!(
        trained.photometric < 0.97 * untrained.photometric,
        "photometric {} vs untrained {}",
        trained.photometric,
        untrained.photometric
    );
    for f in ["config.toml", "log.jsonl", "loss.png", "model.safetensors", "best.safetensors"] {
        assert!(unsup.out_dir.join(f).exists(), "{f} missing");
    }
    let log = std::fs::read_to_string(unsup.out_dir.join("log.jsonl")).unwrap();
    assert!(log.lines().any(|l| l.contains("\"kind\":\"validation\"")));
    assert_eq!(log.lines().filter(|l| l.contains("\"kind\":\"train\"")).count(), 12);
    // Every validation has the mean-depth-map baseline beside the constant.
    for line in log.lines().filter(|l| l.contains("\"kind\":\"validation\"")) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let (map, constant) =
            (v["validation"]["mean_map_abs_rel_median_scaled"].as_f64(), v["validation"]["constant_abs_rel_median_scaled"].as_f64());
        let (map, constant) = (map.expect("the mean map's abs_rel"), constant.unwrap());
        assert!(map > 0.0 && map < 1.0 && map != constant, "mean map {map}, constant {constant}");
    }

    // Weakly supervised from the unsupervised checkpoint: metric depth, far below the
    // untrained network's error, and median(gt) / median(pred) close to 1.
    let mut wsup = fast_config(&data, &dir.path().join("wsup"), 120);
    wsup.mode = TrainMode::Wsup;
    // Moving the disparity heads to metric scale in 120 Adam steps needs a larger step.
    wsup.optim.lr = 3e-3;
    wsup.init_from = Some(out.model_path.clone());
    let out_w = train(&wsup, &TrainInvocation::default()).unwrap();
    let trained_w = validation_of(Some(&out_w.model_path), &wsup);
    let (rmse_w, rmse_0) = (trained_w.depth_rmse.unwrap(), untrained.depth_rmse.unwrap());
    assert!(rmse_w < 0.5 * rmse_0, "wsup depth rmse {rmse_w} vs untrained {rmse_0}");
    let ratio_w = median_ratio(&out_w.model_path, &data);
    let ratio_u = median_ratio(&out.model_path, &data);
    assert!((ratio_w - 1.0).abs() < 0.3, "wsup median ratio {ratio_w} (unsup: {ratio_u})");
    eprintln!(
        "photometric: untrained {:.4}, unsup {:.4}; depth rmse: untrained {rmse_0:.3}, unsup {:.3}, wsup {rmse_w:.3}; median ratio unsup {ratio_u:.3}, wsup {ratio_w:.3}",
        untrained.photometric,
        trained.photometric,
        trained.depth_rmse.unwrap()
    );
    assert!(trained_w.depth_rmse.unwrap() < trained.depth_rmse.unwrap());

    // init_metric_scale: WSup starts from the unsupervised model rescaled to the
    // recorded depth, with its view synthesis unchanged.
    let mut rescaled = fast_config(&data, &dir.path().join("wsup_rescaled"), 1);
    rescaled.mode = TrainMode::Wsup;
    rescaled.init_from = Some(out.model_path.clone());
    rescaled.init_metric_scale = true;
    rescaled.optim.lr = 1e-12;
    train(&rescaled, &TrainInvocation::default()).unwrap();
    let init = rescaled.out_dir.join("init_metric_scale.safetensors");
    let log = std::fs::read_to_string(rescaled.out_dir.join("log.jsonl")).unwrap();
    let line = log.lines().find(|l| l.contains("\"kind\":\"init_metric_scale\"")).expect("the rescale is logged");
    let logged: serde_json::Value = serde_json::from_str(line).unwrap();
    let scale = logged["scale"].as_f64().unwrap();
    assert!((scale / ratio_u - 1.0).abs() < 0.25, "logged scale {scale} vs the unsupervised model's median ratio {ratio_u}");
    let ratio_init = median_ratio(&init, &data);
    assert!((ratio_init - 1.0).abs() < 0.2, "rescaled median ratio {ratio_init} (before: {ratio_u})");
    let at_init = validation_of(Some(&init), &rescaled);
    assert!(
        (at_init.photometric - trained.photometric).abs() < 1e-4 * trained.photometric,
        "photometric {} after rescaling vs {} before",
        at_init.photometric,
        trained.photometric
    );
    // The run's own checkpoints keep the rescaled heads and load without being told.
    let (_, meta) = load_checkpoint(&rescaled.out_dir.join("model.safetensors"), &Device::flex(), None).unwrap();
    assert!((meta.model.depth.disp_scale * scale - unsup.model.model_config().depth.disp_scale).abs() < 1e-9);
}

#[test]
fn weak_supervision_without_recorded_depth_is_refused_naming_the_split() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 12);
    // Strip every depth strip: the snippets keep their frames and poses only.
    for seq in std::fs::read_dir(&data).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()) {
        for f in std::fs::read_dir(&seq).unwrap().map(|e| e.unwrap().path()) {
            if f.to_string_lossy().ends_with("_depth.png") {
                std::fs::remove_file(f).unwrap();
            }
        }
    }
    // Its manifest listed them: a dataset prepared without depth has it rewritten.
    let mut entries = Vec::new();
    for split in ["train", "val"] {
        for line in std::fs::read_to_string(data.join(format!("{split}.txt"))).unwrap().lines() {
            let (seq, id) = line.split_once(' ').unwrap();
            entries.push((seq.to_string(), id.to_string()));
        }
    }
    indoor_geonet::data::write_manifest(&data, &entries).unwrap();
    let mut config = common::fast_config(&data, &dir.path().join("wsup"), 2);
    config.mode = TrainMode::Wsup;
    let e = train(&config, &TrainInvocation::default()).unwrap_err().to_string();
    assert!(e.contains("train.txt") && e.contains("weak supervision needs recorded depth"), "{e}");
    // Unsupervised training needs none.
    config.mode = TrainMode::Unsup;
    config.out_dir = dir.path().join("unsup");
    assert!(train(&config, &TrainInvocation::default()).is_ok());
}

/// `--devices` is checked before anything runs: each device once, a batch at least as
/// large as the device count, no bf16 with several devices, and devices this build has.
#[test]
fn several_devices_are_checked_before_training() {
    let err = |args: &[&str]| {
        let mut all = vec!["train", "--print-config"];
        all.extend(args);
        common::run_args_err(&all)
    };
    let e = err(&["--devices", "cpu,cpu"]);
    assert!(e.contains("device cpu is listed twice (entries 1 and 2)"), "{e}");
    let e = err(&["--devices", "cpu,wgpu:cpu", "--set", "batch_size=1"]);
    assert!(e.contains("a batch of 1 cannot be split over 2 devices"), "{e}");
    let e = err(&["--devices", "cpu,wgpu:cpu", "--precision", "bf16"]);
    assert!(e.contains("bf16 training runs on one cpu device"), "{e}");
    let e = err(&["--devices", "cpu,tpu:0"]);
    assert!(e.contains("tpu:0"), "{e}");
    // Accepted, and written to the configuration as a list.
    let out = common::run_args_ok(&["train", "--print-config", "--devices", "cpu,wgpu:cpu"]);
    assert!(out.contains("devices = [\n    \"cpu\",\n    \"wgpu:cpu\",\n]"), "{out}");
    let out = common::run_args_ok(&["train", "--print-config"]);
    assert!(!out.contains("devices"), "one device: no list: {out}");
}

/// A device of `--devices` this build lacks is refused at start, named as one of
/// `devices`, before any step.
#[cfg(not(feature = "wgpu"))]
#[test]
fn a_device_this_build_lacks_is_refused_naming_devices() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 12);
    let mut config = common::fast_config(&data, &dir.path().join("run"), 2);
    config.devices = vec![indoor_geonet::device::DeviceSpec::Cpu, indoor_geonet::device::DeviceSpec::WgpuCpu];
    let e = train(&config, &TrainInvocation::default()).unwrap_err().to_string();
    assert!(e.contains("invalid devices: wgpu:cpu: this build has no wgpu backend"), "{e}");
    assert!(!dir.path().join("run/model.safetensors").exists());
}

/// Runs trained at once in one process (tests in one binary, the Python package's jobs)
/// get the weights each gets alone: burn's random generator is process-wide, and their
/// seeded initialisations no longer interleave their draws from it.
#[test]
fn runs_trained_at_once_get_the_weights_of_a_run_alone() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path(), 40);
    let run = |name: &str, seed: u64| {
        let mut c = fast_config(&data, &dir.path().join(name), 3);
        c.seed = seed;
        c.validate_every = 1000;
        common::learned_tensors(&train(&c, &TrainInvocation::default()).unwrap().model_path)
    };
    let together: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4u64).map(|i| s.spawn(move || run(&format!("together{i}"), i % 2))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let alone = run("alone", 0);
    assert!(together[0] == alone && together[2] == alone, "seed 0 trained beside other runs differs from seed 0 alone");
    assert!(together[1] == together[3] && together[1] != alone);
}
