//! `indoor-geonet report`: several checkpoints on several datasets, laid out like the paper.

use std::path::PathBuf;

use burn::module::Module;
use burn::tensor::Device;

use crate::data::{Loader, LoaderConfig, SnippetDataset};
use crate::error::{Error, Result};
use crate::eval::{DepthEvalOptions, evaluate_snippets};
use crate::model::load_checkpoint;
use crate::report::{build_section, write_report};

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

/// Runs `indoor-geonet report`.
pub fn run(args: &ReportArgs) -> Result<()> {
    let device = Device::default();
    let mut models = Vec::new();
    for m in &args.models {
        let (name, path) = pair(m, "--model")?;
        let (model, meta) = load_checkpoint(&path, &device, None)?;
        models.push((name, path, model.valid(), meta));
    }
    let first = &models[0].3.model;
    for (name, path, _, meta) in &models[1..] {
        let m = &meta.model;
        if (m.seq_len, m.height, m.width) != (first.seq_len, first.height, first.width) {
            return Err(Error::format(
                path,
                format!(
                    "model {name} takes {}-frame snippets at {}x{}, the first model {}-frame at {}x{}: report models on one input size",
                    m.seq_len, m.height, m.width, first.seq_len, first.height, first.width
                ),
            ));
        }
    }
    let named: Vec<(&str, &crate::model::GeoNetModel)> = models.iter().map(|(n, _, m, _)| (n.as_str(), m)).collect();
    let mut sections = Vec::new();
    for (i, d) in args.datasets.iter().enumerate() {
        let (name, dir) = pair(d, "--data")?;
        let set = SnippetDataset::open(&dir, &args.split, Some(first.seq_len))?;
        if set.is_empty() {
            return Err(Error::format(dir.join(format!("{}.txt", args.split)), "the split is empty"));
        }
        let lc = LoaderConfig::in_order(4, Some((first.height, first.width)));
        let constant = crate::eval::constant_depth_for(&dir, &set, first.seq_len, &DepthEvalOptions::default())?;
        let loader = Loader::new(set, lc)?;
        let evals = named
            .iter()
            .map(|(_, m)| evaluate_snippets(m, &loader, &DepthEvalOptions::default(), constant, &device))
            .collect::<Result<Vec<_>>>()?;
        eprintln!("evaluated {} model(s) on {name}", named.len());
        sections.push(build_section(&name, &loader, &named, &evals, &args.out, &format!("d{i}_"), &device)?);
    }
    let intro = format!(
        "Models: {}. Split: {}.",
        models
            .iter()
            .map(|(n, p, _, meta)| format!("{n} (`{}`, {} steps, {})", p.display(), meta.step, meta.training_mode))
            .collect::<Vec<_>>()
            .join("; "),
        args.split
    );
    let md = write_report(&args.out, &args.title, &intro, &sections)?;
    eprintln!("wrote {} and report.html", md.display());
    Ok(())
}
