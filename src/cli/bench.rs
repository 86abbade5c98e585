//! `indoor-geonet bench`: time the benchmark cases, each in a child process.

use std::path::PathBuf;

use super::shared::DeviceArg;
use crate::bench::{BenchResult, CASES, run_case_on};
use crate::device::DeviceSpec;
use crate::error::{Error, Result};

/// Arguments of `indoor-geonet bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Run only these cases (comma-separated; default all).
    #[arg(long, value_delimiter = ',')]
    pub cases: Vec<String>,
    /// Timed iterations per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 3, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub iterations: usize,
    /// Also write the results as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A prepared snippet dataset for `data_loading` (default: a synthetic corridor,
    /// 5-frame snippets at 144x256, written to a temporary folder).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Print every INDOOR_GEONET_* environment switch (what it does when set and what
    /// runs when not) and exit.
    #[arg(long)]
    pub list_switches: bool,
    #[command(flatten)]
    pub device: DeviceArg,
    /// The devices of `train_step_tiny_n3_b4_multi` (each batch split over them, the
    /// first the main device), e.g. `--devices cpu,wgpu:cpu`; other cases run on the first.
    #[arg(long, value_delimiter = ',', value_name = "D1,D2,...", conflicts_with = "device")]
    pub devices: Vec<DeviceSpec>,
    /// Instead of timing, compare this device with `--device` (the reference, default
    /// cpu): depth predictions, one step's loss terms and gradients, and checkpoints
    /// carried across, from the same weights and batch; prints JSON (also to `--out`).
    #[arg(long, value_name = "DEVICE")]
    pub compare_device: Option<DeviceSpec>,
    /// Snippet height and width of `--compare-device`'s model, pixels.
    #[arg(long, num_args = 2, value_names = ["HEIGHT", "WIDTH"], default_values_t = [48, 64])]
    pub compare_size: Vec<usize>,
    /// Run one case in this process and print its JSON (used by the parent run).
    #[arg(long, hide = true)]
    pub child: Option<String>,
}

/// Runs `indoor-geonet bench`.
pub fn run(args: &BenchArgs) -> Result<()> {
    if args.list_switches {
        print!("{}", crate::switches::switch_table());
        return Ok(());
    }
    if let (Some(out), Some(data)) = (&args.out, &args.data) {
        crate::io::refuse_overwriting_inside(("--out", out), ("--data", data), &crate::data::DATASET_FILES)?;
    }
    let specs = if args.devices.is_empty() { vec![args.device.spec] } else { args.devices.clone() };
    if let Some(case) = &args.child {
        let devices = specs.iter().map(|s| s.device()).collect::<Result<Vec<_>>>()?;
        let result = run_case_on(case, args.iterations.max(1), args.data.as_deref(), &devices)?;
        println!("{}", serde_json::to_string(&result).expect("serialises"));
        return Ok(());
    }
    if let Some(other) = args.compare_device {
        let (reference, reference_name) = args.device.spec.open()?;
        let (device, name) = other.open()?;
        eprintln!("comparing {name} with {reference_name}");
        let scratch = tempfile::tempdir().map_err(|e| Error::io(std::env::temp_dir(), e))?;
        let size = [args.compare_size[0], args.compare_size[1]];
        let c = crate::bench::compare_devices((&reference, &reference_name), (&device, &name), size, 2, scratch.path())?;
        let json = serde_json::to_string_pretty(&c).expect("serialises");
        println!("{json}");
        if let Some(path) = &args.out {
            crate::io::write_atomic(path, |w| w.write_all(json.as_bytes()))?;
        }
        return Ok(());
    }
    // By default every case, the multi-device one where there are several devices.
    let cases: Vec<String> = if args.cases.is_empty() {
        CASES.iter().filter(|c| specs.len() > 1 || !c.ends_with("_multi")).map(|c| c.to_string()).collect()
    } else {
        args.cases.clone()
    };
    // Checked before anything runs (a child's own error would say `--case`, nested).
    if let Some(bad) = cases.iter().find(|c| !CASES.contains(&c.as_str())) {
        return Err(Error::invalid("--cases", format!("unknown case {bad:?}; expected one of {}", CASES.join(", "))));
    }
    for spec in &specs {
        eprintln!("device: {}", spec.open()?.1);
    }
    let exe = std::env::current_exe().map_err(|e| Error::io("indoor-geonet", e))?;
    let mut results: Vec<BenchResult> = Vec::new();
    println!("{:<30} {:>10} {:>12} {:>10}", "case", "seconds", "samples/s", "peak MiB");
    for case in &cases {
        let mut child = std::process::Command::new(&exe);
        let devices: Vec<String> = specs.iter().map(|d| d.to_string()).collect();
        child.args(["bench", "--iterations", &args.iterations.to_string(), "--devices", &devices.join(","), "--child", case]);
        if let Some(d) = &args.data {
            child.arg("--data").arg(d);
        }
        let out = child.output().map_err(|e| Error::io(&exe, e))?;
        if !out.status.success() {
            // The child's own error line, without its program prefix.
            let stderr = String::from_utf8_lossy(&out.stderr);
            let why = stderr.trim().trim_start_matches("indoor-geonet: error: ");
            return Err(Error::invalid(format!("case {case}"), why.to_string()));
        }
        let line = String::from_utf8_lossy(&out.stdout);
        let v: serde_json::Value =
            serde_json::from_str(line.trim()).map_err(|e| Error::invalid("bench", format!("case {case} printed no result: {e}")))?;
        let r = BenchResult {
            case: case.clone(),
            seconds: v["seconds"].as_f64().unwrap_or(f64::NAN),
            iterations: v["iterations"].as_u64().unwrap_or(0) as usize,
            samples: v["samples"].as_u64().unwrap_or(0) as usize,
            peak_mib: v["peak_mib"].as_f64(),
            threads: v["threads"].as_u64().unwrap_or(0) as usize,
            gflop: v["gflop"].as_f64(),
        };
        println!(
            "{:<30} {:>10.4} {:>12.2} {:>10}",
            r.case,
            r.seconds,
            r.samples as f64 / r.seconds,
            r.peak_mib.map(|m| format!("{m:.0}")).unwrap_or_else(|| "-".into())
        );
        results.push(r);
    }
    if let Some(r) = results.iter().find(|r| r.gflop.is_some() && r.seconds > 0.0) {
        // The ceiling the convolutions' products can reach here (bench/reference/compare.py
        // divides every case's GFLOP/s by it).
        println!("SGEMM ceiling ({}): {:.1} GFLOP/s", r.case, r.gflop.unwrap_or(0.0) / r.seconds);
    }
    if let Some(path) = &args.out {
        let json = serde_json::to_string_pretty(&results).expect("serialises");
        crate::io::write_atomic(path, |w| w.write_all(json.as_bytes()))?;
    }
    Ok(())
}
