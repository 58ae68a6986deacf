//! `LelanConfig`: every shape of the policy, with the presets of the released checkpoints.

use burn::config::Config;

use crate::grounding::GroundingHeadConfig;
use crate::vision::{EfficientNetConfig, FilmNetworkConfig};

/// Width of the `lelan` token sequence and of everything after it.
///
/// The whole policy graph is built from one `LelanConfig`; no other place names a shape.
#[derive(Config, Debug, PartialEq)]
pub struct LelanConfig {
    /// Preset name, kept in weight files so a loader can say what it found.
    pub name: String,
    /// Width of the text feature that conditions the FiLM network (512 for CLIP ViT-B/32).
    pub text_dim: usize,
    /// Side of the square current image fed to the FiLM network, pixels (224 official).
    pub image_size_px: usize,
    /// The prompt-conditioned FiLM network (reference §3).
    pub film: FilmNetworkConfig,
    /// History encoder over past frames (`lelan_col` only; `None` for `lelan`).
    pub history: Option<HistoryConfig>,
    /// Token width d_model (official `encoding_size` 256).
    pub d_model: usize,
    /// Attention heads (official 4).
    pub num_heads: usize,
    /// Encoder layers (official 4).
    pub num_layers: usize,
    /// Feed-forward width (official 4 × 256 = 1024).
    pub d_ff: usize,
    /// Hidden widths of the velocity head MLP (official [64, 16]).
    pub head_hidden: Vec<usize>,
    /// Control horizon N: velocity commands per prediction (official 24).
    pub horizon: usize,
    /// Time step of one command, seconds (official 0.333, hard-coded there).
    pub dt_s: f64,
    /// Largest linear velocity the head can output, m/s (official 0.5).
    pub v_max_mps: f64,
    /// Largest angular velocity magnitude the head can output, rad/s (official 1.0).
    pub w_max_radps: f64,
    /// The grounding head ([`crate::grounding`]; ours, trained by `grounding_weight` in a run
    /// file); `None`, every preset and every file written before the head existed, builds
    /// none. Its `channels` must be the FiLM network's.
    pub grounding: Option<GroundingHeadConfig>,
    /// Paths the velocity head proposes, with a selector that picks the commands
    /// ([`crate::head::VelocityHeadConfig::path_modes`]; ours, trained by winner-takes-all in
    /// `lelan-train`); `None`, every preset and every file written before it existed, is the
    /// official head's one path. At least 2 when given.
    pub path_modes: Option<usize>,
}

/// The EfficientNet history branch of `lelan_col` (reference §5).
#[derive(Config, Debug, PartialEq)]
pub struct HistoryConfig {
    /// Past frames before the current one (official `context_size` 1).
    pub context_frames: usize,
    /// Side of every history frame, pixels (official 96).
    pub image_size_px: usize,
    /// The encoder itself.
    pub encoder: EfficientNetConfig,
}

impl LelanConfig {
    /// The released `lelan` checkpoint (`wo_col_loss_wo_temp.pth`, train/config/lelan.yaml):
    /// one FiLM token, CLIP ViT-B/32 text, 224×224 input.
    pub fn official() -> Self {
        Self {
            name: "official".into(),
            text_dim: 512,
            image_size_px: 224,
            film: FilmNetworkConfig::official(512),
            history: None,
            d_model: 256,
            num_heads: 4,
            num_layers: 4,
            d_ff: 1024,
            head_hidden: vec![64, 16],
            horizon: 24,
            dt_s: 0.333,
            v_max_mps: 0.5,
            w_max_radps: 1.0,
            grounding: None,
            path_modes: None,
        }
    }

    /// The released `lelan_col` checkpoints (`wo_col_loss.pth`, `with_col_loss.pth`,
    /// train/config/lelan_col.yaml): `official()` plus two EfficientNet-B0 tokens from the
    /// 96×96 frames t−1 and t.
    pub fn official_col() -> Self {
        Self {
            name: "official_col".into(),
            history: Some(HistoryConfig {
                context_frames: 1,
                image_size_px: 96,
                encoder: EfficientNetConfig::b0(),
            }),
            ..Self::official()
        }
    }

    /// The same graph as `official()` at small widths and 96×96 input, so that it trains on a
    /// 2-core CPU in minutes. Not a released model: our own preset for the default policy.
    pub fn tiny() -> Self {
        Self {
            name: "tiny".into(),
            text_dim: 128,
            image_size_px: 96,
            film: FilmNetworkConfig::tiny(128),
            history: None,
            d_model: 64,
            num_heads: 4,
            num_layers: 2,
            d_ff: 256,
            head_hidden: vec![64, 16],
            horizon: 24,
            dt_s: 0.333,
            v_max_mps: 0.5,
            w_max_radps: 1.0,
            grounding: None,
            path_modes: None,
        }
    }

    /// `tiny()` with a small EfficientNet history branch over 1 past frame at 64×64.
    pub fn tiny_col() -> Self {
        Self {
            name: "tiny_col".into(),
            history: Some(HistoryConfig {
                context_frames: 1,
                image_size_px: 64,
                encoder: EfficientNetConfig::tiny(),
            }),
            ..Self::tiny()
        }
    }

    /// A preset by name: `official`, `official_col`, `tiny`, `tiny_col`.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "official" | "lelan" => Some(Self::official()),
            "official_col" | "lelan_col" => Some(Self::official_col()),
            "tiny" => Some(Self::tiny()),
            "tiny_col" => Some(Self::tiny_col()),
            _ => None,
        }
    }

    /// Names accepted by [`LelanConfig::preset`].
    pub const PRESETS: [&'static str; 4] = ["official", "official_col", "tiny", "tiny_col"];

    /// Number of tokens entering the transformer: history frames + current frame + FiLM token.
    pub fn num_tokens(&self) -> usize {
        match &self.history {
            Some(h) => h.context_frames + 2,
            None => 1,
        }
    }

    /// Checks the relations between fields that the graph needs; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !self.d_model.is_multiple_of(self.num_heads) {
            return Err(format!(
                "d_model {} is not divisible by num_heads {}",
                self.d_model, self.num_heads
            ));
        }
        if self.film.text_dim != self.text_dim {
            return Err(format!(
                "film.text_dim {} differs from text_dim {}",
                self.film.text_dim, self.text_dim
            ));
        }
        if self.horizon < 2 {
            return Err(format!("horizon {} must be at least 2", self.horizon));
        }
        if !(self.dt_s > 0.0 && self.v_max_mps > 0.0 && self.w_max_radps > 0.0) {
            return Err(format!(
                "dt_s {}, v_max_mps {}, w_max_radps {} must be positive",
                self.dt_s, self.v_max_mps, self.w_max_radps
            ));
        }
        self.film.output_side(self.image_size_px)?;
        if let Some(k) = self.path_modes
            && k < 2
        {
            return Err(format!(
                "path_modes {k} must be at least 2 (leave it out for the one path of the official head)"
            ));
        }
        if let Some(g) = &self.grounding {
            if g.channels != self.film.channels {
                return Err(format!(
                    "grounding.channels {} differs from film.channels {}",
                    g.channels, self.film.channels
                ));
            }
            if g.fused && self.history.is_some() {
                return Err(
                    "a fused grounding head is not built for presets with a history encoder".into(),
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_round_trip_through_json() {
        for name in LelanConfig::PRESETS {
            let config = LelanConfig::preset(name).expect("preset exists");
            config.validate().expect("preset is valid");
            let json = serde_json::to_string(&config).expect("serialise");
            let back: LelanConfig = serde_json::from_str(&json).expect("deserialise");
            assert_eq!(back, config);
        }
    }

    #[test]
    fn official_flattened_film_output_is_4096() {
        // Reference §1: feature_size 4096 = 1024 × 2 × 2.
        let c = LelanConfig::official();
        let side = c.film.output_side(224).expect("valid");
        assert_eq!(side, 2);
        assert_eq!(c.film.feature_dim(224).expect("valid"), 4096);
        assert_eq!(LelanConfig::official_col().num_tokens(), 3);
    }
}
