//! The prompt API: cached = uncached = the 77-token path, rows in batches, bad prompts,
//! truncation, and the training feature cache with its invalidation.

use lelan_model::text::{
    CacheState, ClipTextConfig, ClipTokenizer, FeatureCache, Padding, PromptEncoder, PromptError,
};
use lelan_tests::{device, scratch_dir, values};

fn encoder(seed: u64) -> PromptEncoder {
    let device = device();
    device.seed(seed);
    PromptEncoder::new(
        ClipTokenizer::openai(),
        ClipTextConfig::tiny().init(&device),
        device,
    )
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn cached_real_length_and_full_context_agree() {
    let enc = encoder(1);
    let prompt = "go to the white and grey chair";
    let first = values(enc.encode(prompt).expect("encodes").feature);
    let second = values(enc.encode(prompt).expect("cached").feature);
    assert_eq!(first, second, "a cache hit returns the same feature");
    let tokens = enc.tokenizer().expect("a CLIP encoder").tokenize(prompt);
    let full = values(enc.tower().expect("a CLIP encoder").forward(
        &[tokens],
        Padding::FullContext,
        &device(),
    ));
    // Causal mask: the padding after EOT cannot change the pooled row.
    assert!(
        max_abs_diff(&first, &full) < 1e-5,
        "real-length vs 77 tokens: {}",
        max_abs_diff(&first, &full)
    );
    // A batch of prompts of different lengths gives each prompt its own feature.
    let batch = values(
        enc.encode_batch(&["go to the door", prompt])
            .expect("batch"),
    );
    let dim = first.len();
    assert!(max_abs_diff(&batch[dim..], &first) < 1e-5);
}

#[test]
fn rows_in_batches_are_each_prompts_own_feature() {
    let enc = encoder(6);
    let prompts = [
        "go to the door",
        "go to the white and grey chair",
        "head to the fridge near the grey monitor",
        "approach the lamp",
        "go to the chair on the left",
    ];
    // Batches of 2 over 5 prompts: the last chunk holds one.
    let rows = enc.encode_rows(&prompts, 2).expect("rows");
    assert_eq!(rows.len(), prompts.len());
    for (prompt, row) in prompts.iter().zip(&rows) {
        let own = values(enc.encode(prompt).expect("encodes").feature);
        let row: Vec<f64> = row.iter().map(|&v| v as f64).collect();
        assert_eq!(row.len(), own.len(), "{prompt}");
        assert!(
            max_abs_diff(&row, &own) < 1e-5,
            "{prompt}: {}",
            max_abs_diff(&row, &own)
        );
    }
    assert!(enc.encode_rows(&["go to the chair", " "], 1).is_err());
}

#[test]
fn empty_and_whitespace_prompts_are_rejected() {
    let enc = encoder(2);
    for bad in ["", "   ", "\t\n", "\u{7}"] {
        let err = enc.encode(bad).expect_err("must be rejected");
        assert_eq!(
            err,
            PromptError::Empty {
                prompt: bad.to_owned()
            }
        );
        assert!(enc.encode_batch(&["go to the chair", bad]).is_err());
    }
}

#[test]
fn long_prompts_are_truncated_and_say_by_how_much() {
    let enc = encoder(3);
    let long = format!("go to the chair {}", "and the table ".repeat(30));
    let n_bpe = enc.tokenizer().expect("a CLIP encoder").encode(&long).len();
    let out = enc.encode(&long).expect("encodes");
    assert_eq!(out.dropped_tokens, n_bpe - 75);
    // The feature is that of the first 75 BPE tokens.
    let tokens = enc.tokenizer().expect("a CLIP encoder").tokenize(&long);
    assert_eq!(tokens.ids.len(), 77);
    let direct = values(enc.tower().expect("a CLIP encoder").forward(
        &[tokens],
        Padding::RealLength,
        &device(),
    ));
    assert_eq!(values(out.feature), direct);
}

#[test]
fn feature_cache_is_reused_and_invalidated_by_new_weights() {
    let dir = scratch_dir("feature-cache");
    let path = dir.join("text_features.safetensors");
    let enc = encoder(4);
    let (mut cache, state) =
        FeatureCache::open(&path, enc.tower().expect("a CLIP encoder")).expect("open");
    assert_eq!(state, CacheState::New);
    let prompts = ["go to the chair", "go to the door", "go to the chair"];
    assert_eq!(
        cache.fill(prompts, &enc, 8).expect("fill"),
        2,
        "two distinct prompts"
    );
    assert_eq!(
        cache.fill(prompts, &enc, 8).expect("fill"),
        0,
        "nothing new the second time"
    );
    cache.save(&path).expect("save");
    let expected: Vec<f32> = values(enc.encode("go to the door").expect("encodes").feature)
        .iter()
        .map(|v| *v as f32)
        .collect();
    let stored = cache.get("go to the door").expect("cached");
    assert!(
        stored
            .iter()
            .zip(&expected)
            .all(|(a, b)| (a - b).abs() < 1e-5)
    );

    let (reopened, state) =
        FeatureCache::open(&path, enc.tower().expect("a CLIP encoder")).expect("reopen");
    assert_eq!(state, CacheState::Reused);
    assert_eq!(reopened, cache);

    let other = encoder(5);
    let (fresh, state) = FeatureCache::open(&path, other.tower().expect("a CLIP encoder"))
        .expect("reopen with other weights");
    assert_eq!(state, CacheState::Invalidated);
    assert!(fresh.is_empty());
}
