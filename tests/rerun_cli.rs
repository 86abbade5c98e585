//! `--rerun FILE.rrd` on `predict`, `odometry` and `eval model` (built with the `rerun`
//! feature): each writes a recording that Rerun's own decoder reads back with the
//! documented entities.

mod common;

use std::path::Path;

use common::{bin, run_ok};

use indoor_geonet::io::recording::{RecordingContents, read_recording};

fn tiny_checkpoint(dir: &Path) -> std::path::PathBuf {
    common::init_tiny_checkpoint(&dir.join("tiny.safetensors"), [common::H, common::W])
}

fn assert_view(c: &RecordingContents, steps: usize, ground_truth: bool) {
    assert!(c.has("world", "ViewCoordinates"), "{c:?}");
    assert!(c.has("world/camera", "Transform3D") && c.rows("world/camera") == steps, "{c:?}");
    assert!(c.has("world/camera/image", "Pinhole") && c.has("world/camera/image", "Image"), "{c:?}");
    assert!(c.has("world/camera/image/depth", "DepthImage") && c.rows("world/camera/image/depth") == steps, "{c:?}");
    assert_eq!(c.has("world/camera/image/ground_truth_depth", "DepthImage"), ground_truth, "{c:?}");
    assert!(c.has("world/camera/points", "Points3D") && c.rows("world/camera/points") == steps, "{c:?}");
}

#[test]
fn predict_odometry_and_eval_write_recordings() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(tmp.path(), 12);
    let ckpt = tiny_checkpoint(tmp.path());

    // predict on a folder of images: one view per image, on the `image` timeline.
    let rrd = tmp.path().join("predict.rrd");
    let images = tmp.path().join("seq0/rgb");
    let count = std::fs::read_dir(&images).unwrap().count();
    run_ok(
        bin()
            .args(["predict", "--quiet", "--checkpoint"])
            .arg(&ckpt)
            .arg("--input")
            .arg(&images)
            .arg("--out")
            .arg(tmp.path().join("p"))
            .arg("--rerun")
            .arg(&rrd),
    );
    let c = read_recording(&rrd).unwrap();
    assert!(c.timelines.contains(&"image".to_string()), "{c:?}");
    assert_view(&c, count, false);

    // odometry on a TUM recording with ground truth: three paths and a view per pose.
    let rrd = tmp.path().join("odometry.rrd");
    let stderr = run_ok(
        bin()
            .args(["odometry", "--checkpoint"])
            .arg(&ckpt)
            .arg("--input")
            .arg(tmp.path().join("seq0"))
            .arg("--out")
            .arg(tmp.path().join("o"))
            .arg("--rerun")
            .arg(&rrd),
    );
    let poses = std::fs::read_to_string(tmp.path().join("o/trajectory.tum")).unwrap().lines().count();
    assert!(stderr.contains(&format!("({poses} frames)")), "{stderr}");
    let c = read_recording(&rrd).unwrap();
    assert_view(&c, poses, true);
    for path in ["predicted", "aligned", "ground_truth"] {
        assert!(c.has(&format!("world/trajectory/{path}"), "LineStrips3D"), "{path}: {c:?}");
        assert_eq!(c.rows(&format!("world/{path}_camera")), poses, "{path}: {c:?}");
    }

    // eval model: the reference view of every validation snippet, with ground truth.
    let rrd = tmp.path().join("eval.rrd");
    let stderr = run_ok(bin().args(["eval", "model", "--checkpoint"]).arg(&ckpt).arg("--data").arg(&data).arg("--rerun").arg(&rrd));
    let snippets: usize = stderr.split("(").last().unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!(snippets > 0, "{stderr}");
    let c = read_recording(&rrd).unwrap();
    assert!(c.timelines.contains(&"snippet".to_string()), "{c:?}");
    assert_view(&c, snippets, true);
}

#[test]
fn an_unwritable_recording_fails_before_the_work() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(tmp.path());
    let out = bin()
        .args(["odometry", "--checkpoint"])
        .arg(&ckpt)
        .arg("--input")
        .arg(tmp.path())
        .arg("--out")
        .arg(tmp.path().join("o"))
        .arg("--rerun")
        .arg(tmp.path().join("missing/dir/x.rrd"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("x.rrd"), "{stderr}");
    assert!(!tmp.path().join("o").exists(), "no work was done");
}
