//! The frozen MiniLM sentence encoder against its reference: token ids of Hugging Face
//! `tokenizers` and embeddings of `sentence-transformers` (all-MiniLM-L6-v2), for the 18
//! prompts of `tests/fixtures/minilm/prompts.json` (punctuation, accents, CJK, an emoji, a
//! zero-width space, a 120-letter word, 300 words cut to 256 tokens), made by
//! `tests/fixtures/minilm/make_expected.py`.

use std::path::Path;

use lelan_model::text::{MINILM_FEATURE_SCALE, WordPiece, load_prompt_encoder};
use lelan_model::weights::read_file;
use lelan_tests::{device, minilm_weights, relative_error, values};

fn fixture() -> (Vec<String>, Vec<Vec<u32>>, Vec<Vec<f32>>) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/minilm");
    let text = std::fs::read_to_string(dir.join("prompts.json")).expect("prompts.json");
    let prompts: Vec<String> = serde_json::from_str(&text).expect("a JSON list of prompts");
    let bytes = std::fs::read(dir.join("expected.safetensors")).expect("expected.safetensors");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let ids = st.tensor("token_ids").expect("token_ids");
    let width = ids.shape()[1];
    let ids: Vec<Vec<u32>> = ids
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect::<Vec<_>>()
        .chunks(width)
        .map(|row| row.iter().filter(|&&i| i >= 0).map(|&i| i as u32).collect())
        .collect();
    let file = read_file(&dir.join("expected.safetensors")).expect("expected.safetensors");
    let e = &file.tensors["embeddings"];
    let embeddings = e.data.chunks(e.shape[1]).map(<[f32]>::to_vec).collect();
    assert_eq!((ids.len(), e.shape[0]), (prompts.len(), prompts.len()));
    (prompts, ids, embeddings)
}

#[test]
fn wordpiece_ids_equal_hugging_face_tokenizers() {
    let (prompts, ids, _) = fixture();
    let tokenizer = WordPiece::minilm();
    for (prompt, expected) in prompts.iter().zip(&ids) {
        assert_eq!(&tokenizer.tokenize(prompt).ids, expected, "{prompt:?}");
    }
    // The 300-word prompt is cut to 256 tokens, [SEP] last.
    let longest = ids.iter().map(Vec::len).max();
    assert_eq!(longest, Some(256));
}

#[test]
fn sentence_embeddings_equal_sentence_transformers() {
    let (prompts, _, expected) = fixture();
    let device = device();
    let encoder = load_prompt_encoder(&minilm_weights(), &device).expect("MiniLM weights");
    assert_eq!(encoder.dim(), 384);
    // One padded batch (lengths 6 to 256) and each prompt alone give the reference.
    let all: Vec<&str> = prompts.iter().map(String::as_str).collect();
    let batch = values(encoder.encode_batch(&all).expect("encode"));
    for (i, (prompt, reference)) in prompts.iter().zip(&expected).enumerate() {
        let row: Vec<f64> = batch[i * 384..(i + 1) * 384]
            .iter()
            .map(|v| v / MINILM_FEATURE_SCALE)
            .collect();
        let err = relative_error(&row, reference);
        assert!(err < 1e-4, "{prompt:?}: batched, relative error {err:.2e}");
        let alone: Vec<f64> = values(encoder.encode(prompt).expect("encode").feature)
            .iter()
            .map(|v| v / MINILM_FEATURE_SCALE)
            .collect();
        let err = relative_error(&alone, reference);
        assert!(err < 1e-4, "{prompt:?}: alone, relative error {err:.2e}");
    }
}

#[test]
fn an_empty_prompt_is_refused_by_name() {
    let device = device();
    let encoder = load_prompt_encoder(&minilm_weights(), &device).expect("MiniLM weights");
    let err = encoder
        .encode(" \t\u{200b} ")
        .expect_err("nothing to encode");
    assert!(err.to_string().contains("empty after cleaning"), "{err}");
}
