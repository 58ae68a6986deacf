//! BERT's uncased WordPiece tokenizer, as Hugging Face `tokenizers` runs it for
//! all-MiniLM-L6-v2 (`BertNormalizer` with lowercase and accent stripping, `BertPreTokenizer`,
//! `WordPiece` with `##` continuations, `[CLS] … [SEP]`): clean (drop NUL, U+FFFD and other
//! control or format characters, every whitespace to a space), put spaces around CJK
//! ideographs, NFD and drop nonspacing marks, lowercase; split at whitespace and around every
//! punctuation character; each word to its longest vocabulary pieces from the left, `[UNK]`
//! for a word longer than 100 characters or one the pieces cannot cover.

use std::collections::HashMap;
use std::io::Read;
use std::sync::OnceLock;

use unicode_normalization::UnicodeNormalization;

/// The vocabulary of all-MiniLM-L6-v2 (Apache-2.0, `assets/minilm/LICENSE`).
static VOCAB_GZ: &[u8] = include_bytes!("../../assets/minilm/vocab.txt.gz");

/// Longest sequence the sentence encoder reads, `[CLS]` and `[SEP]` included
/// (sentence-transformers' `max_seq_length` for all-MiniLM-L6-v2).
pub const MINILM_MAX_TOKENS: usize = 256;

/// A word longer than this (in characters) is `[UNK]`.
const MAX_WORD_CHARS: usize = 100;

/// Token ids of one prompt, `[CLS]` first and `[SEP]` last.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WordPieceTokens {
    /// Vocabulary ids.
    pub ids: Vec<u32>,
    /// Pieces cut to fit [`MINILM_MAX_TOKENS`] (0 unless the prompt was too long).
    pub dropped: usize,
}

/// The tokenizer: vocabulary and special ids.
#[derive(Debug, Clone)]
pub struct WordPiece {
    vocab: HashMap<String, u32>,
    unk: u32,
    cls: u32,
    sep: u32,
}

impl WordPiece {
    /// all-MiniLM-L6-v2's tokenizer (its vocabulary is compiled in).
    pub fn minilm() -> Self {
        static VOCAB: OnceLock<WordPiece> = OnceLock::new();
        VOCAB
            .get_or_init(|| {
                let mut text = String::new();
                flate2::read::GzDecoder::new(VOCAB_GZ)
                    .read_to_string(&mut text)
                    .expect("the compiled-in vocabulary is gzipped UTF-8");
                Self::from_vocab(&text).expect("the compiled-in vocabulary has the special tokens")
            })
            .clone()
    }

    /// A tokenizer from a `vocab.txt` (one piece per line, the line number its id); `None`
    /// when `[UNK]`, `[CLS]` or `[SEP]` is missing.
    pub fn from_vocab(text: &str) -> Option<Self> {
        let vocab: HashMap<String, u32> = text
            .lines()
            .enumerate()
            .map(|(i, piece)| (piece.to_owned(), i as u32))
            .collect();
        Some(Self {
            unk: *vocab.get("[UNK]")?,
            cls: *vocab.get("[CLS]")?,
            sep: *vocab.get("[SEP]")?,
            vocab,
        })
    }

    /// Vocabulary size.
    pub fn vocab_size(&self) -> usize {
        self.vocab.len()
    }

    /// The pieces' ids of `text`, without `[CLS]` and `[SEP]`.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let mut ids = Vec::new();
        for word in pre_tokenize(&normalize(text)) {
            self.push_word(&word, &mut ids);
        }
        ids
    }

    /// `[CLS]`, the pieces (cut to fit [`MINILM_MAX_TOKENS`]), `[SEP]`.
    pub fn tokenize(&self, text: &str) -> WordPieceTokens {
        let pieces = self.encode(text);
        let room = MINILM_MAX_TOKENS - 2;
        let dropped = pieces.len().saturating_sub(room);
        let mut ids = Vec::with_capacity(pieces.len().min(room) + 2);
        ids.push(self.cls);
        ids.extend_from_slice(&pieces[..pieces.len().min(room)]);
        ids.push(self.sep);
        WordPieceTokens { ids, dropped }
    }

    /// Greedy longest-match-first pieces of one word.
    fn push_word(&self, word: &str, ids: &mut Vec<u32>) {
        if word.chars().count() > MAX_WORD_CHARS {
            ids.push(self.unk);
            return;
        }
        let mut pieces = Vec::new();
        let mut start = 0;
        while start < word.len() {
            let mut end = word.len();
            let found = loop {
                let piece = &word[start..end];
                let id = if start > 0 {
                    self.vocab.get(&format!("##{piece}"))
                } else {
                    self.vocab.get(piece)
                };
                if let Some(&id) = id {
                    break Some(id);
                }
                // One character shorter (to the previous char boundary).
                match piece.char_indices().next_back() {
                    Some((i, _)) if i > 0 => end = start + i,
                    _ => break None,
                }
            };
            match found {
                Some(id) => pieces.push(id),
                None => {
                    ids.push(self.unk);
                    return;
                }
            }
            start = end;
        }
        ids.extend(pieces);
    }
}

/// `BertNormalizer` (clean text, CJK spacing, accents stripped, lowercase).
fn normalize(text: &str) -> String {
    let mut spaced = String::with_capacity(text.len());
    for c in text.chars() {
        if c == '\0' || c == '\u{fffd}' || is_control(c) {
            continue;
        }
        if is_whitespace(c) {
            spaced.push(' ');
        } else if is_cjk(c) {
            spaced.push(' ');
            spaced.push(c);
            spaced.push(' ');
        } else {
            spaced.push(c);
        }
    }
    spaced
        .nfd()
        .filter(|&c| !is_nonspacing_mark(c))
        .collect::<String>()
        .to_lowercase()
}

/// `BertPreTokenizer`: split at whitespace, each punctuation character a word of its own.
fn pre_tokenize(text: &str) -> Vec<String> {
    let mut words = Vec::new();
    let mut word = String::new();
    for c in text.chars() {
        if c.is_whitespace() || is_punctuation(c) {
            if !word.is_empty() {
                words.push(std::mem::take(&mut word));
            }
            if is_punctuation(c) {
                words.push(c.to_string());
            }
        } else {
            word.push(c);
        }
    }
    if !word.is_empty() {
        words.push(word);
    }
    words
}

fn is_whitespace(c: char) -> bool {
    matches!(c, '\t' | '\n' | '\r') || c.is_whitespace()
}

fn category_regexes() -> &'static [regex::Regex; 3] {
    static RE: OnceLock<[regex::Regex; 3]> = OnceLock::new();
    RE.get_or_init(|| {
        [r"^\p{C}$", r"^\p{P}$", r"^\p{Mn}$"]
            .map(|p| regex::Regex::new(p).expect("a valid Unicode category class"))
    })
}

fn in_category(c: char, which: usize) -> bool {
    let mut buf = [0u8; 4];
    category_regexes()[which].is_match(c.encode_utf8(&mut buf))
}

/// A control, format, unassigned or private-use character (category C), not tab or newline.
fn is_control(c: char) -> bool {
    !matches!(c, '\t' | '\n' | '\r') && in_category(c, 0)
}

/// ASCII punctuation (symbols such as `$`, `+`, `^` included, as BERT counts them) or
/// Unicode category P.
fn is_punctuation(c: char) -> bool {
    c.is_ascii_punctuation() || (!c.is_ascii() && in_category(c, 1))
}

fn is_nonspacing_mark(c: char) -> bool {
    !c.is_ascii() && in_category(c, 2)
}

/// The CJK Unified Ideographs blocks BERT spaces out.
fn is_cjk(c: char) -> bool {
    matches!(c as u32,
        0x4E00..=0x9FFF
        | 0x3400..=0x4DBF
        | 0x20000..=0x2A6DF
        | 0x2A700..=0x2B73F
        | 0x2B740..=0x2B81F
        | 0x2B820..=0x2CEAF
        | 0xF900..=0xFAFF
        | 0x2F800..=0x2FA1F)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pieces(text: &str) -> Vec<String> {
        let wp = WordPiece::minilm();
        let by_id: HashMap<u32, &String> = wp.vocab.iter().map(|(k, &v)| (v, k)).collect();
        wp.encode(text)
            .into_iter()
            .map(|id| by_id[&id].clone())
            .collect()
    }

    #[test]
    fn words_split_into_the_longest_pieces_from_the_left() {
        assert_eq!(
            pieces("Go to the CHAIR!!"),
            ["go", "to", "the", "chair", "!", "!"]
        );
        assert_eq!(
            pieces("tabs\tand\nnewlines"),
            ["tab", "##s", "and", "new", "##lines"]
        );
        assert_eq!(pieces("café Ångström"), ["cafe", "ang", "##strom"]);
        assert_eq!(pieces("x\u{200b}chair"), ["x", "##chai", "##r"]);
        assert_eq!(pieces(&"ab".repeat(51)), ["[UNK]"]);
    }

    #[test]
    fn a_long_prompt_is_cut_to_the_encoders_length() {
        let wp = WordPiece::minilm();
        let t = wp.tokenize(&"go to the chair ".repeat(100));
        assert_eq!(t.ids.len(), MINILM_MAX_TOKENS);
        assert_eq!(t.dropped, 400 - (MINILM_MAX_TOKENS - 2));
        assert_eq!((t.ids[0], t.ids[MINILM_MAX_TOKENS - 1]), (wp.cls, wp.sep));
        assert_eq!(wp.vocab_size(), 30522);
    }
}
