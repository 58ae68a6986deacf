//! The CLIP text side: cleaning, the BPE tokenizer, the text tower, and a feature cache.

mod clean;
mod tokenizer;

pub use clean::{clean, fix_text, html_unescape};
pub use tokenizer::{CONTEXT_LENGTH, ClipTokenizer, EOT, SOT, Tokens};
