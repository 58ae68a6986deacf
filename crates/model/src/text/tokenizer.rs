//! The CLIP byte-level BPE tokenizer with OpenAI's ids (`openai/CLIP: clip/simple_tokenizer.py`).
//!
//! The vocabulary is `bpe_simple_vocab_16e6.txt.gz`, shipped in `assets/clip/` with its MIT
//! licence (copyright OpenAI). We ship the file rather than depend on `instant-clip-tokenizer`
//! (whose only release does no text cleaning and spells the special tokens differently) or
//! `tokenizers` (which needs a `tokenizer.json` no registry package provides).

use std::collections::HashMap;
use std::io::Read;

use regex::Regex;

use super::clean::clean;

/// Id of `<|startoftext|>`.
pub const SOT: u32 = 49406;
/// Id of `<|endoftext|>`.
pub const EOT: u32 = 49407;
/// Context length of CLIP's text tower.
pub const CONTEXT_LENGTH: usize = 77;
/// Merges used (lines 1..=48 894 of the vocabulary file).
const MERGES: usize = 49152 - 256 - 2;

static VOCAB_GZ: &[u8] = include_bytes!("../../assets/clip/bpe_simple_vocab_16e6.txt.gz");

/// Token ids of one prompt, `[SOT, bpe…, EOT]`, at most [`CONTEXT_LENGTH`] long.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tokens {
    /// The ids, without padding.
    pub ids: Vec<u32>,
    /// BPE tokens dropped to fit the context (0 unless truncated).
    pub dropped: usize,
}

impl Tokens {
    /// Position of the first EOT, where the text tower pools.
    pub fn eot_position(&self) -> usize {
        self.ids
            .iter()
            .position(|&id| id == EOT)
            .unwrap_or(self.ids.len().saturating_sub(1))
    }
}

/// The tokenizer: byte table, vocabulary, merge ranks, split pattern, and a cache of words.
#[derive(Debug)]
pub struct ClipTokenizer {
    byte_encoder: [char; 256],
    encoder: HashMap<String, u32>,
    ranks: HashMap<(String, String), usize>,
    pattern: Regex,
    cache: std::sync::Mutex<HashMap<String, Vec<u32>>>,
}

/// GPT-2's reversible byte → printable character table, and the byte order in which Python's
/// dict yields it (printable bytes first): the order of vocabulary ids 0..256.
fn bytes_to_unicode() -> ([char; 256], Vec<u8>) {
    let mut printable: Vec<u32> = (b'!' as u32..=b'~' as u32)
        .chain(0xa1..=0xac)
        .chain(0xae..=0xff)
        .collect();
    let mut chars: Vec<u32> = printable.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !printable.contains(&b) {
            printable.push(b);
            chars.push(256 + n);
            n += 1;
        }
    }
    let mut table = ['\0'; 256];
    for (&b, c) in printable.iter().zip(chars) {
        table[b as usize] = char::from_u32(c).unwrap_or('\0');
    }
    (table, printable.into_iter().map(|b| b as u8).collect())
}

impl ClipTokenizer {
    /// The tokenizer of CLIP ViT-B/32 from the shipped vocabulary.
    pub fn openai() -> Self {
        let mut text = String::new();
        flate2::read::GzDecoder::new(VOCAB_GZ)
            .read_to_string(&mut text)
            .unwrap_or_else(|e| panic!("the shipped CLIP vocabulary does not decompress: {e}"));
        Self::from_merges(&text)
    }

    /// A tokenizer from the text of a `bpe_simple_vocab` file (header line, then merges).
    pub fn from_merges(text: &str) -> Self {
        let (byte_encoder, id_order) = bytes_to_unicode();
        let merges: Vec<(String, String)> = text
            .lines()
            .skip(1)
            .take(MERGES)
            .filter_map(|l| l.split_once(' ').map(|(a, b)| (a.to_owned(), b.to_owned())))
            .collect();
        let symbols: Vec<char> = id_order.iter().map(|&b| byte_encoder[b as usize]).collect();
        let mut vocab: Vec<String> = symbols.iter().map(|c| c.to_string()).collect();
        vocab.extend(symbols.iter().map(|c| format!("{c}</w>")));
        vocab.extend(merges.iter().map(|(a, b)| format!("{a}{b}")));
        vocab.push("<|startoftext|>".into());
        vocab.push("<|endoftext|>".into());
        let encoder = vocab
            .into_iter()
            .enumerate()
            .map(|(i, v)| (v, i as u32))
            .collect();
        let ranks = merges
            .into_iter()
            .enumerate()
            .map(|(i, m)| (m, i))
            .collect();
        let pattern = Regex::new(r"(?i)<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+")
            .unwrap_or_else(|e| panic!("CLIP split pattern: {e}"));
        Self {
            byte_encoder,
            encoder,
            ranks,
            pattern,
            cache: Default::default(),
        }
    }

    /// Vocabulary size (49 408 for OpenAI's file).
    pub fn vocab_size(&self) -> usize {
        self.encoder.len()
    }

    /// BPE of one pre-token (already byte-mapped), as ids.
    fn bpe(&self, token: &str) -> Vec<u32> {
        if let Some(ids) = self.cache.lock().ok().and_then(|c| c.get(token).cloned()) {
            return ids;
        }
        let special = matches!(token, "<|startoftext|>" | "<|endoftext|>");
        let mut word: Vec<String> = if special {
            vec![token.to_owned()]
        } else {
            let chars: Vec<char> = token.chars().collect();
            let mut w: Vec<String> = chars.iter().map(|c| c.to_string()).collect();
            if let Some(last) = w.last_mut() {
                last.push_str("</w>");
            }
            w
        };
        while word.len() > 1 {
            let best = word
                .windows(2)
                .filter_map(|p| {
                    self.ranks
                        .get(&(p[0].clone(), p[1].clone()))
                        .map(|r| (*r, p[0].clone(), p[1].clone()))
                })
                .min();
            let Some((_, first, second)) = best else {
                break;
            };
            let mut merged = Vec::with_capacity(word.len());
            let mut i = 0;
            while i < word.len() {
                if i + 1 < word.len() && word[i] == first && word[i + 1] == second {
                    merged.push(format!("{first}{second}"));
                    i += 2;
                } else {
                    merged.push(word[i].clone());
                    i += 1;
                }
            }
            word = merged;
        }
        // Every symbol is in the vocabulary: bytes, bytes with </w>, merges and specials.
        let ids: Vec<u32> = word
            .iter()
            .filter_map(|s| self.encoder.get(s).copied())
            .collect();
        if let Ok(mut c) = self.cache.lock() {
            c.insert(token.to_owned(), ids.clone());
        }
        ids
    }

    /// BPE ids of `text` after cleaning, without SOT/EOT (OpenAI's `encode`).
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let cleaned = clean(text);
        let mut ids = Vec::new();
        for m in self.pattern.find_iter(&cleaned) {
            let mapped: String = m
                .as_str()
                .bytes()
                .map(|b| self.byte_encoder[b as usize])
                .collect();
            ids.extend(self.bpe(&mapped));
        }
        ids
    }

    /// `clip.tokenize(text, truncate=True)` without the zero padding: `[SOT] + bpe + [EOT]`,
    /// cut to 77 with the last id set to EOT; `dropped` says how many BPE tokens were cut.
    pub fn tokenize(&self, text: &str) -> Tokens {
        let bpe = self.encode(text);
        let room = CONTEXT_LENGTH - 2;
        let dropped = bpe.len().saturating_sub(room);
        let mut ids = Vec::with_capacity(CONTEXT_LENGTH);
        ids.push(SOT);
        ids.extend(bpe.into_iter().take(room));
        ids.push(EOT);
        Tokens { ids, dropped }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_example_and_vocabulary_size() {
        let t = ClipTokenizer::openai();
        assert_eq!(t.vocab_size(), 49408);
        // clip.md §4: "go to the red chair".
        assert_eq!(
            t.tokenize("go to the red chair").ids,
            vec![49406, 861, 531, 518, 736, 4269, 49407]
        );
        let long = t.tokenize(&"a ".repeat(100));
        assert_eq!((long.ids.len(), long.dropped, long.ids[76]), (77, 25, EOT));
    }
}
