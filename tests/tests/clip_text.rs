//! The CLIP text tower against OpenAI's `encode_text`: formula weights written under OpenAI
//! names, loaded through the loader, features for the manifest's 8 prompts within relative
//! error 1e-4; the same weights under Hugging Face names and under LeLaN's `text_encoder.`
//! prefix give the same features; real-length and 77-token runs agree.

use std::collections::BTreeMap;

use lelan_model::text::{ClipTextConfig, ClipTokenizer, Padding, load_clip};
use lelan_model::weights::{
    HostTensor, formula::formula_weights, read_file, to_bytes, write_atomic,
};
use lelan_tests::{device, parity_dir, relative_error, scratch_dir, values};

const TOLERANCE: f64 = 1e-4;

fn manifest() -> (BTreeMap<String, HostTensor>, Vec<String>) {
    let path = parity_dir().join("clip_text_weights_manifest.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let json: serde_json::Value = serde_json::from_str(&text).expect("manifest JSON");
    let prompts = json["prompts"]
        .as_array()
        .expect("prompts")
        .iter()
        .map(|p| p.as_str().expect("prompt").to_owned())
        .collect();
    (formula_weights(&text).expect("formula weights"), prompts)
}

fn expected_ids() -> Vec<Vec<u32>> {
    let bytes =
        std::fs::read(parity_dir().join("clip_text_expected.safetensors")).expect("fixture");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let view = st.tensor("token_ids").expect("token_ids");
    let ids: Vec<u32> = view
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")) as u32)
        .collect();
    ids.chunks(77).map(|row| row.to_vec()).collect()
}

/// OpenAI names → Hugging Face names and layouts (clip.md §3).
fn to_hugging_face(openai: &BTreeMap<String, HostTensor>) -> BTreeMap<String, HostTensor> {
    let transpose = |t: &HostTensor| {
        let (r, c) = (t.shape[0], t.shape[1]);
        let mut d = vec![0f32; r * c];
        for i in 0..r {
            for j in 0..c {
                d[j * r + i] = t.data[i * c + j];
            }
        }
        HostTensor::new(vec![c, r], d)
    };
    let mut hf = BTreeMap::new();
    for (k, t) in openai {
        let k = k.as_str();
        if let Some(rest) = k.strip_prefix("transformer.resblocks.") {
            let (i, name) = rest.split_once('.').expect("block index");
            let base = format!("text_model.encoder.layers.{i}");
            if let Some(kind) = name.strip_prefix("attn.in_proj_") {
                let rows = t.shape[0] / 3;
                let per = t.data.len() / 3;
                for (p, proj) in ["q_proj", "k_proj", "v_proj"].iter().enumerate() {
                    let mut shape = t.shape.clone();
                    shape[0] = rows;
                    hf.insert(
                        format!("{base}.self_attn.{proj}.{kind}"),
                        HostTensor::new(shape, t.data[p * per..(p + 1) * per].to_vec()),
                    );
                }
                continue;
            }
            let mapped = name
                .replace("attn.out_proj", "self_attn.out_proj")
                .replace("ln_1", "layer_norm1")
                .replace("ln_2", "layer_norm2")
                .replace("mlp.c_fc", "mlp.fc1")
                .replace("mlp.c_proj", "mlp.fc2");
            hf.insert(format!("{base}.{mapped}"), t.clone());
        } else {
            match k {
                "token_embedding.weight" => hf.insert(
                    "text_model.embeddings.token_embedding.weight".into(),
                    t.clone(),
                ),
                "positional_embedding" => hf.insert(
                    "text_model.embeddings.position_embedding.weight".into(),
                    t.clone(),
                ),
                "ln_final.weight" => {
                    hf.insert("text_model.final_layer_norm.weight".into(), t.clone())
                }
                "ln_final.bias" => hf.insert("text_model.final_layer_norm.bias".into(), t.clone()),
                "text_projection" => hf.insert("text_projection.weight".into(), transpose(t)),
                other => panic!("unmapped key {other}"),
            };
        }
    }
    hf.insert(
        "text_model.embeddings.position_ids".into(),
        HostTensor::new(vec![1, 77], (0..77).map(|i| i as f32).collect()),
    );
    hf
}

#[test]
fn text_features_match_openai_for_every_naming() {
    let (weights, prompts) = manifest();
    let dir = scratch_dir("clip");
    let device = device();
    let tokenizer = ClipTokenizer::openai();
    let tokens: Vec<_> = prompts.iter().map(|p| tokenizer.tokenize(p)).collect();
    for (t, expected) in tokens.iter().zip(expected_ids()) {
        let mut padded = t.ids.clone();
        padded.resize(77, 0);
        assert_eq!(padded, expected, "token ids of a manifest prompt");
    }
    let reference = &read_file(&parity_dir().join("clip_text_expected.safetensors"))
        .expect("fixture")
        .tensors["text_features"];
    let dim = reference.shape[1];

    let mut prefixed: BTreeMap<String, HostTensor> = weights
        .iter()
        .map(|(k, t)| (format!("text_encoder.{k}"), t.clone()))
        .collect();
    prefixed.insert(
        "dist_pred_net.network.0.bias".into(),
        HostTensor::new(vec![64], vec![0.0; 64]),
    );
    prefixed.insert(
        "text_encoder.logit_scale".into(),
        HostTensor::new(vec![], vec![4.6]),
    );
    let namings = [
        ("openai", weights.clone()),
        ("hugging_face", to_hugging_face(&weights)),
        ("lelan_prefixed", prefixed),
    ];
    for (name, tensors) in namings {
        let path = dir.join(format!("{name}.safetensors"));
        write_atomic(&path, &to_bytes(&tensors, &Default::default())).expect("write");
        let (tower, report) = load_clip(&ClipTextConfig::vit_b32(), &path, &device).expect("loads");
        // 16 per block (Q, K, V, out, 2 norms, 2 MLP layers; weight + bias each) + 5 others.
        assert_eq!(report.loaded, 12 * 16 + 5, "{name}: parameters loaded");
        for padding in [Padding::RealLength, Padding::FullContext] {
            let features = values(tower.forward(&tokens, padding, &device));
            let mut worst = 0f64;
            for (i, prompt) in prompts.iter().enumerate() {
                let err = relative_error(
                    &features[i * dim..(i + 1) * dim],
                    &reference.data[i * dim..(i + 1) * dim],
                );
                assert!(
                    err < TOLERANCE,
                    "{name} {padding:?} {prompt:?}: relative error {err:e}"
                );
                worst = worst.max(err);
            }
            eprintln!(
                "{name} {padding:?}: worst relative error over {} prompts {worst:.2e}",
                prompts.len()
            );
        }
    }
    let _ = std::fs::remove_dir_all(dir);
}
