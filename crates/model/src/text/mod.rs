//! The CLIP text side: cleaning, the BPE tokenizer, the text tower, and a feature cache.

mod clean;
mod encoder;
mod tokenizer;
mod tower;
mod weights;

pub use clean::{clean, fix_text, html_unescape};
pub use encoder::{CacheState, EncodedPrompt, FeatureCache, PromptEncoder, PromptError};
pub use tokenizer::{CONTEXT_LENGTH, ClipTokenizer, EOT, SOT, Tokens};
pub use tower::{
    CausalSelfAttention, ClipBlock, ClipTextConfig, ClipTextTower, Padding, quick_gelu,
};
pub use weights::{ClipNaming, apply_clip, load_clip};
