//! The official PyTorch names of every parameter (reference §8) and how each maps onto ours.

/// How a file tensor becomes one of our parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Same layout.
    Same,
    /// PyTorch Linear weight `[out, in]` → burn `[in, out]`.
    Transposed,
    /// Rows `part·len .. (part+1)·len` of a fused `in_proj` tensor (0 = Q, 1 = K, 2 = V), then
    /// transposed if it is a weight.
    FusedPart {
        /// 0, 1 or 2.
        part: usize,
        /// Rows per part (d_model).
        rows: usize,
        /// Whether it is a weight (transpose after slicing).
        weight: bool,
    },
}

/// Prefixes of tensors that released checkpoints store but the policy never uses (reference §8,
/// §16): accepted and reported, never loaded.
pub const UNUSED_PREFIXES: [(&str, &str); 5] = [
    (
        "vision_encoder.sa_layer.",
        "untrained copy of the encoder layer",
    ),
    (
        "vision_encoder.film_model.final_classifier.",
        "FiLM classifier head, never called",
    ),
    (
        "vision_encoder.obs_encoder._fc.",
        "EfficientNet ImageNet classifier, unused",
    ),
    (
        "vision_encoder.positional_encoding.pos_enc",
        "sinusoidal buffer, recomputed",
    ),
    (
        "text_encoder.",
        "CLIP, loaded by the text tower, not by the policy",
    ),
];

/// Why a file tensor is not loaded, if it is one of the known unused ones.
pub fn unused_reason(key: &str) -> Option<&'static str> {
    UNUSED_PREFIXES
        .iter()
        .find(|(p, _)| key.starts_with(p))
        .map(|(_, why)| *why)
}

/// A native parameter path split into its modules and PyTorch's leaf name (`weight` for
/// burn's `weight`/`gamma`, `bias` for `bias`/`beta`; `None` for any other leaf), with the
/// layout a PyTorch file stores it in (a `Linear` weight transposed).
pub(crate) fn torch_leaf(
    native: &str,
    linear_weight: bool,
) -> Option<(Vec<&str>, &'static str, Layout)> {
    let mut parts: Vec<&str> = native.split('.').collect();
    let leaf = match parts.pop()? {
        "gamma" | "weight" => "weight",
        "beta" | "bias" => "bias",
        _ => return None,
    };
    let layout = if linear_weight {
        Layout::Transposed
    } else {
        Layout::Same
    };
    Some((parts, leaf, layout))
}

/// The official key of a native parameter path and how to convert it; `None` if the path is
/// not part of the official graph. `linear_weight` tells whether the parameter is the weight
/// of a burn `Linear` (stored transposed in PyTorch).
pub fn official_key(native: &str, linear_weight: bool, d_model: usize) -> Option<(String, Layout)> {
    let (path, leaf, layout) = torch_leaf(native, linear_weight)?;
    let path = path.as_slice();
    const VE: &str = "vision_encoder";
    const OE: &str = "vision_encoder.obs_encoder";
    let conv_norm = |m: &str| match m {
        "conv" => Some("0"),
        "norm" => Some("2"),
        _ => None,
    };
    let key = match path {
        ["film", "generator"] => format!("{VE}.film_model.film_param_generator.{leaf}"),
        ["film", "stem", i, m] => format!(
            "{VE}.film_model.initial_feature_extractor.layers.{i}.{}.{leaf}",
            conv_norm(m)?
        ),
        ["film", "residual", i, m @ ("conv1" | "conv2" | "norm2")] => {
            format!("{VE}.film_model.residual_blocks.{i}.{m}.{leaf}")
        }
        ["film", "deep", i, m] => format!(
            "{VE}.film_model.intermediate_feature_extractor.layers.{i}.{}.{leaf}",
            conv_norm(m)?
        ),
        ["film_projection"] => format!("{VE}.compress_goal_enc.{leaf}"),
        ["history", "projection"] => format!("{VE}.compress_obs_enc.{leaf}"),
        ["history", "encoder", "stem", "conv"] => format!("{OE}._conv_stem.{leaf}"),
        ["history", "encoder", "stem", "norm"] => format!("{OE}._bn0.{leaf}"),
        ["history", "encoder", "head", "conv"] => format!("{OE}._conv_head.{leaf}"),
        ["history", "encoder", "head", "norm"] => format!("{OE}._bn1.{leaf}"),
        [
            "history",
            "encoder",
            "blocks",
            n,
            m @ ("se_reduce" | "se_expand"),
        ] => format!("{OE}._blocks.{n}._{m}.{leaf}"),
        ["history", "encoder", "blocks", n, part, sub] => {
            let name = match (*part, *sub) {
                ("expand", "conv") => "_expand_conv",
                ("expand", "norm") => "_bn0",
                ("depthwise", "conv") => "_depthwise_conv",
                ("depthwise", "norm") => "_bn1",
                ("project", "conv") => "_project_conv",
                ("project", "norm") => "_bn2",
                _ => return None,
            };
            format!("{OE}._blocks.{n}.{name}.{leaf}")
        }
        ["layers", i, "attention", qkv @ ("query" | "key" | "value")] => {
            let part = match *qkv {
                "query" => 0,
                "key" => 1,
                _ => 2,
            };
            let fused = Layout::FusedPart {
                part,
                rows: d_model,
                weight: leaf == "weight",
            };
            return Some((
                format!("{VE}.sa_encoder.layers.{i}.self_attn.in_proj_{leaf}"),
                fused,
            ));
        }
        ["layers", i, "attention", "output"] => {
            format!("{VE}.sa_encoder.layers.{i}.self_attn.out_proj.{leaf}")
        }
        ["layers", i, m @ ("norm1" | "norm2" | "linear1" | "linear2")] => {
            format!("{VE}.sa_encoder.layers.{i}.{m}.{leaf}")
        }
        ["head", "layers", j] => format!(
            "dist_pred_net.network.{}.{leaf}",
            2 * j.parse::<usize>().ok()?
        ),
        _ => return None,
    };
    Some((key, layout))
}

/// The shape the file tensor must have for a parameter of burn shape `ours`.
pub fn expected_file_shape(ours: &[usize], layout: Layout) -> Vec<usize> {
    match layout {
        Layout::Same => ours.to_vec(),
        Layout::Transposed => ours.iter().rev().copied().collect(),
        Layout::FusedPart { rows, weight, .. } => {
            if weight {
                vec![3 * rows, ours[0]]
            } else {
                vec![3 * rows]
            }
        }
    }
}

/// Converts the file tensor's data (already shape-checked) to our layout.
pub fn convert(data: &[f32], file_shape: &[usize], layout: Layout) -> Vec<f32> {
    let transpose = |rows: usize, cols: usize, src: &[f32]| {
        let mut out = vec![0f32; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                out[c * rows + r] = src[r * cols + c];
            }
        }
        out
    };
    match layout {
        Layout::Same => data.to_vec(),
        Layout::Transposed => transpose(file_shape[0], file_shape[1], data),
        Layout::FusedPart { part, rows, weight } => {
            let cols = if weight { file_shape[1] } else { 1 };
            let slice = &data[part * rows * cols..(part + 1) * rows * cols];
            if weight {
                transpose(rows, cols, slice)
            } else {
                slice.to_vec()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_reference_section_8() {
        let k = |n: &str, lin: bool| official_key(n, lin, 256).map(|(k, _)| k);
        assert_eq!(
            k("film.stem.1.norm.gamma", false).as_deref(),
            Some("vision_encoder.film_model.initial_feature_extractor.layers.1.2.weight")
        );
        assert_eq!(
            k("history.encoder.blocks.3.expand.norm.beta", false).as_deref(),
            Some("vision_encoder.obs_encoder._blocks.3._bn0.bias")
        );
        assert_eq!(
            k("head.layers.2.weight", true).as_deref(),
            Some("dist_pred_net.network.4.weight")
        );
        let (key, layout) =
            official_key("layers.3.attention.value.weight", true, 256).expect("maps");
        assert_eq!(
            key,
            "vision_encoder.sa_encoder.layers.3.self_attn.in_proj_weight"
        );
        assert_eq!(
            layout,
            Layout::FusedPart {
                part: 2,
                rows: 256,
                weight: true
            }
        );
    }

    #[test]
    fn fused_split_takes_the_right_rows_and_transposes() {
        // in_proj [3·2, 3]: rows 0–1 Q, 2–3 K, 4–5 V; element = 10·row + col.
        let data: Vec<f32> = (0..6)
            .flat_map(|r| (0..3).map(move |c| (10 * r + c) as f32))
            .collect();
        let k = convert(
            &data,
            &[6, 3],
            Layout::FusedPart {
                part: 1,
                rows: 2,
                weight: true,
            },
        );
        // burn [in=3, out=2]: k[c][r] = 10·(2 + r) + c.
        assert_eq!(k, vec![20.0, 30.0, 21.0, 31.0, 22.0, 32.0]);
    }
}
