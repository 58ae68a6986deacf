//! The text side: CLIP's cleaning, BPE tokenizer and text tower; the frozen MiniLM sentence
//! encoder and its WordPiece tokenizer; the prompt encoder over either, and a feature cache.

mod clean;
mod encoder;
mod minilm;
mod tokenizer;
mod tower;
mod weights;
mod wordpiece;

pub use clean::{clean, fix_text, html_unescape};
pub use encoder::{
    CacheState, EncodedPrompt, FeatureCache, MINILM_FEATURE_SCALE, PromptEncoder, PromptError,
};
pub use minilm::{BertLayer, MiniLm, MiniLmConfig, apply_minilm, is_bert_file};
pub use tokenizer::{CONTEXT_LENGTH, ClipTokenizer, EOT, SOT, Tokens};
pub use tower::{
    CausalSelfAttention, ClipBlock, ClipTextConfig, ClipTextTower, Padding, quick_gelu,
};
pub use weights::{ClipNaming, apply_clip, load_clip, load_prompt_encoder};
pub use wordpiece::{MINILM_MAX_TOKENS, WordPiece, WordPieceTokens};
