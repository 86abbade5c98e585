//! End-to-end tests of `indoor-geonet model`.

mod common;

#[test]
fn init_then_summary_of_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny.safetensors");
    let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/resnet_basic_state.safetensors");
    let out = common::bin()
        .args(["model", "init", "--encoder", "tiny", "--snippet-len", "3", "--height", "64", "--width", "96", "--imagenet"])
        .arg(&fixture)
        .arg("--out")
        .arg(&ckpt)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("loaded") && stderr.contains("0 missing"), "{stderr}");
    let out = common::bin().args(["model", "summary", "--checkpoint"]).arg(&ckpt).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("encoder tiny") && stdout.contains("init-imagenet"), "{stdout}");
    assert!(stdout.contains("depth.disp1") && stdout.contains("[1, 1, 64, 96]"), "{stdout}");
    assert!(stdout.contains("pose.pred") && stdout.contains("[1, 12, 1, 1]"), "{stdout}");
    // An existing file is never overwritten, whether a checkpoint or the import's input.
    let before = std::fs::read(&ckpt).unwrap();
    for out_path in [&ckpt, &fixture] {
        let out = common::bin().args(["model", "init", "--encoder", "tiny", "--snippet-len", "3", "--out"]).arg(out_path).output().unwrap();
        assert_eq!(out.status.code(), Some(2));
        assert!(String::from_utf8_lossy(&out.stderr).contains("already exists"), "{}", String::from_utf8_lossy(&out.stderr));
    }
    assert_eq!(std::fs::read(&ckpt).unwrap(), before);
}

/// A state dict none of whose tensors the encoder has is refused, not imported as nothing.
#[test]
fn an_import_that_matches_nothing_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let foreign = dir.path().join("foreign.safetensors");
    let data: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2], &data).unwrap();
    std::fs::write(&foreign, safetensors::serialize([("classifier.weight", view)], None).unwrap()).unwrap();
    let ckpt = dir.path().join("init.safetensors");
    let out = common::bin()
        .args(["model", "init", "--encoder", "tiny", "--snippet-len", "3", "--imagenet"])
        .arg(&foreign)
        .arg("--out")
        .arg(&ckpt)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("foreign.safetensors") && stderr.contains("no tensor in it matches") && stderr.contains("classifier.weight"),
        "{stderr}"
    );
    assert!(!ckpt.exists());
}

#[test]
fn summary_of_the_paper_configuration() {
    let out = common::bin().args(["model", "summary", "--encoder", "resnet50"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("encoder 23508032"), "{stdout}");
    assert!(stdout.contains("[1, 2048, 5, 8]"), "{stdout}");
}

#[test]
fn bad_options_are_reported() {
    let out = common::bin().args(["model", "summary", "--encoder", "vgg"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("resnet50"));
    let out = common::bin().args(["model", "summary", "--encoder", "tiny", "--snippet-len", "4"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("snippet_len"));
}

/// `model verify` passes a checkpoint as written and refuses one with a changed byte,
/// naming it; exit status 2 as every refused input.
#[test]
fn verify_passes_a_checkpoint_and_refuses_a_changed_byte() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = common::init_tiny_checkpoint(&dir.path().join("tiny.safetensors"), [48, 64]);
    let ok = common::run_args_ok::<&std::ffi::OsStr>(&["model".as_ref(), "verify".as_ref(), ckpt.as_os_str()]);
    assert!(ok.contains("ok:") && ok.contains("matches") && ok.contains("3-frame snippets"), "{ok}");
    let mut bytes = std::fs::read(&ckpt).unwrap();
    let last = bytes.len() - 3;
    bytes[last] ^= 0x01;
    let damaged = dir.path().join("damaged.safetensors");
    std::fs::write(&damaged, &bytes).unwrap();
    let e = common::run_args_err::<&std::ffi::OsStr>(&["model".as_ref(), "verify".as_ref(), damaged.as_os_str()]);
    assert!(e.contains("damaged.safetensors") && e.contains("SHA-256"), "{e}");
    // Prediction refuses it too, rather than giving wrong depth.
    let frame = dir.path().join("frame.png");
    indoor_geonet::io::write_rgb(&frame, &vec![0.5; 3 * 48 * 64], 64, 48).unwrap();
    let e = common::run_args_err::<&std::ffi::OsStr>(&[
        "predict".as_ref(),
        "--checkpoint".as_ref(),
        damaged.as_os_str(),
        "--input".as_ref(),
        frame.as_os_str(),
        "--out".as_ref(),
        dir.path().join("out").as_os_str(),
    ]);
    assert!(e.contains("damaged checkpoint"), "{e}");
}
