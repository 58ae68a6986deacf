//! The CLIP tokenizer against `clip.tokenize(text, truncate=True)` of the OpenAI package on
//! every case of clip_tokenizer_cases.json (navigation prompts and edge cases).

use lelan_model::text::ClipTokenizer;
use lelan_tests::parity_dir;

#[test]
fn every_fixture_case_has_openai_ids() {
    let path = parity_dir().join("clip_tokenizer_cases.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let json: serde_json::Value = serde_json::from_str(&text).expect("cases JSON");
    let cases = json["cases"].as_array().expect("cases");
    let tokenizer = ClipTokenizer::openai();
    let mut wrong = Vec::new();
    for case in cases {
        let prompt = case["text"].as_str().expect("text");
        let expected: Vec<u32> = case["ids"]
            .as_array()
            .expect("ids")
            .iter()
            .map(|v| v.as_u64().expect("id") as u32)
            .collect();
        let got = tokenizer.tokenize(prompt).ids;
        if got != expected {
            wrong.push(format!("{prompt:?}: got {got:?}, OpenAI {expected:?}"));
        }
    }
    assert!(cases.len() >= 267, "only {} cases", cases.len());
    assert!(
        wrong.is_empty(),
        "{} of {} cases differ:\n{}",
        wrong.len(),
        cases.len(),
        wrong.join("\n")
    );
}
