//! End-to-end test of `indoor-geonet report` on models trained for a few steps.

mod common;

use indoor_geonet::train::{TrainInvocation, TrainMode, train};

#[test]
fn report_writes_markdown_html_and_every_figure() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 24);
    let unsup = train(&common::fast_config(&data, &dir.path().join("unsup"), 3), &TrainInvocation::default()).unwrap().model_path;
    let mut w = common::fast_config(&data, &dir.path().join("wsup"), 3);
    w.mode = TrainMode::Wsup;
    w.init_from = Some(unsup.clone());
    let wsup = train(&w, &TrainInvocation::default()).unwrap().model_path;
    let out = dir.path().join("report");
    let result = common::bin()
        .arg("report")
        .arg("--model")
        .arg(format!("UnSup={}", unsup.display()))
        .arg("--model")
        .arg(format!("WSup={}", wsup.display()))
        .arg("--data")
        .arg(format!("synthetic={}", data.display()))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    for text in [&md, &html] {
        assert!(text.contains("Table 1") && text.contains("Table 2") && text.contains("UnSup") && text.contains("WSup"));
    }
    assert_eq!(md.lines().filter(|l| l.starts_with("| UnSup |") || l.starts_with("| WSup |")).count(), 4);
    // The HTML renders the Markdown: tables, code spans and images, no literal markup.
    assert!(html.matches("<table>").count() >= 2 && html.contains("<code>"), "{html}");
    assert!(!html.contains('`') && !html.contains("|---"), "Markdown left unrendered: {html}");
    assert!(html.contains("<img src=\"figures/d0_figure1.png\""));
    for name in ["d0_figure1.png", "d0_figure2.png"] {
        assert!(md.contains(name) && html.contains(name));
        let img = image::open(out.join("figures").join(name)).unwrap();
        assert_eq!(img.width(), 4 * 192 + 12, "{name}: 4 panels of 3x64 px");
    }
    let bad = common::bin().args(["report", "--model", "just-a-path", "--data", "x=y", "--out"]).arg(&out).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("NAME=PATH"));
    // Two models of one name would share their figures' files.
    let twice = common::bin()
        .args(["report", "--model", "U=a.safetensors", "--model", "u=b.safetensors", "--data", "x=y", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(twice.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&twice.stderr).contains("given twice"), "{}", String::from_utf8_lossy(&twice.stderr));
}
