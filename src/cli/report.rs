//! `indoor-geonet report`: several checkpoints on several datasets, laid out like the paper.

use std::path::PathBuf;

use burn::tensor::Device;

use crate::error::{Error, Result};
use crate::report::report_checkpoints;

/// Arguments of `indoor-geonet report`.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// A model as NAME=CHECKPOINT (repeatable), e.g. `--model UnSup=runs/unsup/best.safetensors`.
    #[arg(long = "model", value_name = "NAME=CHECKPOINT", required = true)]
    pub models: Vec<String>,
    /// A prepared snippet dataset as NAME=DIR (repeatable).
    #[arg(long = "data", value_name = "NAME=DIR", required = true)]
    pub datasets: Vec<String>,
    /// Which split of each dataset.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Output folder: report.md, report.html, figures/.
    #[arg(long)]
    pub out: PathBuf,
    /// Report title.
    #[arg(long, default_value = "indoor-geonet report")]
    pub title: String,
}

fn pair(text: &str, field: &str) -> Result<(String, PathBuf)> {
    let (name, path) = text.split_once('=').ok_or_else(|| Error::invalid(field, format!("expected NAME=PATH, found {text:?}")))?;
    if name.is_empty() {
        return Err(Error::invalid(field, format!("empty name in {text:?}")));
    }
    Ok((name.to_string(), PathBuf::from(path)))
}

/// Refuses two entries whose names are one in figure file names ([`crate::report::slug`]:
/// case and punctuation aside): the report's rows and sections would be ambiguous, and a
/// model's figures would overwrite the other's.
fn distinct(entries: &[(String, PathBuf)], field: &str) -> Result<()> {
    for (i, (a, _)) in entries.iter().enumerate() {
        if let Some((b, _)) = entries[..i].iter().find(|(b, _)| crate::report::slug(b) == crate::report::slug(a)) {
            return Err(Error::invalid(field, format!("the name {a:?} is given twice (as {b:?} too): give each a name of its own")));
        }
    }
    Ok(())
}

/// Runs `indoor-geonet report`.
pub fn run(args: &ReportArgs) -> Result<()> {
    let models = args.models.iter().map(|m| pair(m, "--model")).collect::<Result<Vec<_>>>()?;
    let datasets = args.datasets.iter().map(|d| pair(d, "--data")).collect::<Result<Vec<_>>>()?;
    distinct(&models, "--model")?;
    distinct(&datasets, "--data")?;
    let md = report_checkpoints(&models, &datasets, &args.split, &args.out, &args.title, &Device::flex())?;
    eprintln!("wrote {} and report.html", md.display());
    Ok(())
}
