//! `indoor-geonet bench`: time the benchmark cases, each in a child process.

use std::path::PathBuf;

use crate::bench::{BenchResult, CASES, run_case};
use crate::error::{Error, Result};

/// Arguments of `indoor-geonet bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Run only these cases (comma-separated; default all).
    #[arg(long, value_delimiter = ',')]
    pub cases: Vec<String>,
    /// Timed iterations per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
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
    /// Run one case in this process and print its JSON (used by the parent run).
    #[arg(long, hide = true)]
    pub child: Option<String>,
}

/// Runs `indoor-geonet bench`.
pub fn run(args: &BenchArgs) -> Result<()> {
    if args.list_switches {
        print!("{}", crate::cpu::switches::switch_table());
        return Ok(());
    }
    if let Some(case) = &args.child {
        println!("{}", serde_json::to_string(&run_case(case, args.iterations.max(1), args.data.as_deref())?).expect("serialises"));
        return Ok(());
    }
    let cases: Vec<String> = if args.cases.is_empty() { CASES.iter().map(|c| c.to_string()).collect() } else { args.cases.clone() };
    // Checked before anything runs (a child's own error would say `--case`, nested).
    if let Some(bad) = cases.iter().find(|c| !CASES.contains(&c.as_str())) {
        return Err(Error::invalid("--cases", format!("unknown case {bad:?}; expected one of {}", CASES.join(", "))));
    }
    let exe = std::env::current_exe().map_err(|e| Error::io("indoor-geonet", e))?;
    let mut results: Vec<BenchResult> = Vec::new();
    println!("{:<28} {:>10} {:>12} {:>10}", "case", "seconds", "samples/s", "peak MiB");
    for case in &cases {
        let mut child = std::process::Command::new(&exe);
        child.args(["bench", "--iterations", &args.iterations.to_string(), "--child", case]);
        if let Some(d) = &args.data {
            child.arg("--data").arg(d);
        }
        let out = child.output().map_err(|e| Error::io(&exe, e))?;
        if !out.status.success() {
            return Err(Error::invalid("--cases", format!("case {case} failed: {}", String::from_utf8_lossy(&out.stderr).trim())));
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
        };
        println!(
            "{:<28} {:>10.4} {:>12.2} {:>10}",
            r.case,
            r.seconds,
            r.samples as f64 / r.seconds,
            r.peak_mib.map(|m| format!("{m:.0}")).unwrap_or_else(|| "-".into())
        );
        results.push(r);
    }
    if let Some(path) = &args.out {
        let json = serde_json::to_string_pretty(&results).expect("serialises");
        crate::io::write_atomic(path, |w| w.write_all(json.as_bytes()))?;
    }
    Ok(())
}
