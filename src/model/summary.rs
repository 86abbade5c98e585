//! Layer-by-layer summaries of the networks (`indoor-geonet model summary`).

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::efficientnet::LITE0_TAPS;
use super::{Encoder, GeoNetModel, ModelConfig, count_parameters};

/// One line of a summary: a named layer (or group), its output shape for the
/// configured input, and its parameter count.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerSummary {
    /// `depth.` or `pose.` followed by the layer path.
    pub name: String,
    /// Output shape `[batch, C, H, W]` for a batch of one at the configured size.
    pub output: [usize; 4],
    /// Parameters of this layer alone (0 for encoder feature taps, which count the
    /// whole encoder stage that produced them).
    pub params: usize,
}

/// Runs both networks on zeros of the configured size and lists every layer.
pub fn summarize(model: &GeoNetModel, config: &ModelConfig, device: &Device) -> Vec<LayerSummary> {
    let model = model.valid();
    let mut rows = Vec::new();
    let depth = &model.depth;
    let stage_params = |name: &str| -> usize {
        if let Some(tap) = name.strip_prefix("encoder.x").and_then(|i| i.parse::<usize>().ok()) {
            return encoder_stage_params(&depth.encoder, tap);
        }
        match name {
            "upconv5" => count_parameters(&depth.upconv5),
            "iconv5" => count_parameters(&depth.iconv5),
            "upconv4" => count_parameters(&depth.upconv4),
            "iconv4" => count_parameters(&depth.iconv4),
            "disp4" => count_parameters(&depth.disp4),
            "upconv3" => count_parameters(&depth.upconv3),
            "iconv3" => count_parameters(&depth.iconv3),
            "disp3" => count_parameters(&depth.disp3),
            "upconv2" => count_parameters(&depth.upconv2),
            "iconv2" => count_parameters(&depth.iconv2),
            "disp2" => count_parameters(&depth.disp2),
            "upconv1" => count_parameters(&depth.upconv1),
            "iconv1" => count_parameters(&depth.iconv1),
            "disp1" => count_parameters(&depth.disp1),
            _ => 0,
        }
    };
    let input = Tensor::<4>::zeros([1, 3, config.height, config.width], device);
    depth.forward_traced(input, &mut |name, t| {
        rows.push(LayerSummary { name: format!("depth.{name}"), output: t.dims(), params: stage_params(name) });
    });
    let snippet = Tensor::<4>::zeros([1, 3 * config.snippet_len, config.height, config.width], device);
    let pose = &model.pose;
    pose.trace(snippet, &mut |name, t| {
        let params = match name.strip_prefix("convs.").and_then(|i| i.parse::<usize>().ok()) {
            Some(i) => count_parameters(&pose.convs[i]),
            None if name == "lite" => count_parameters(&pose.lite),
            None => count_parameters(&pose.pred),
        };
        rows.push(LayerSummary { name: format!("pose.{name}"), output: t.dims(), params });
    });
    rows
}

/// Parameters of the encoder stage that ends at feature `tap` (0..4).
fn encoder_stage_params(encoder: &Encoder, tap: usize) -> usize {
    match encoder {
        Encoder::ResNet(e) => match tap {
            0 => count_parameters(&e.conv1) + count_parameters(&e.bn1),
            1 => count_parameters(&e.layer1),
            2 => count_parameters(&e.layer2),
            3 => count_parameters(&e.layer3),
            _ => count_parameters(&e.layer4),
        },
        Encoder::Lite(e) => {
            let first = if tap == 0 { 0 } else { LITE0_TAPS[tap - 1] + 1 };
            let blocks: usize = e.blocks[first..=LITE0_TAPS[tap]].iter().map(count_parameters).sum();
            blocks + if tap == 0 { count_parameters(&e.conv_stem) + count_parameters(&e.bn0) } else { 0 }
        }
    }
}
