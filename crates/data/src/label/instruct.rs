//! Instruct: "go to …" prompts from a description — paraphrases and noisy variants — from a
//! language model over a chat endpoint, or offline from templates.

use serde_json::json;

use super::LabelError;
use super::chat::ChatEndpoint;

/// The instruct stage.
pub trait Instructor {
    /// Prompts for an object described as `description`.
    fn instruct(&mut self, description: &str) -> Result<Vec<String>, LabelError>;
    /// Where prompts come from, recorded with every label.
    fn source(&self) -> String;
}

/// An LLM over an OpenAI-compatible chat endpoint, asked for `count` prompts, one per line.
#[derive(Debug, Clone)]
pub struct ChatInstructor {
    /// The model's endpoint.
    pub endpoint: ChatEndpoint,
    /// Prompts asked for.
    pub count: usize,
}

/// What the LLM is asked (`{n}` and `{d}` are filled in).
pub const INSTRUCT_PROMPT: &str = "Write {n} short instructions telling a robot to go to the {d}. \
Mix plain paraphrases with noisy variants (synonyms, extra words, a longer request). One \
instruction per line, no numbering, no quotes.";

/// The instructions in a model's answer: one per line, bullets, numbering and quotes removed.
pub fn parse_lines(text: &str) -> Vec<String> {
    text.lines()
        .map(|l| {
            l.trim()
                .trim_start_matches(|c: char| {
                    c.is_ascii_digit() || c == '.' || c == ')' || c == '-' || c == '*' || c == '•'
                })
                .trim()
                .trim_matches(|c: char| c == '"' || c == '\'')
                .trim_end_matches('.')
                .to_string()
        })
        .filter(|l| !l.is_empty())
        .collect()
}

impl Instructor for ChatInstructor {
    fn instruct(&mut self, description: &str) -> Result<Vec<String>, LabelError> {
        let text = INSTRUCT_PROMPT
            .replace("{n}", &self.count.to_string())
            .replace("{d}", description);
        let reply = self
            .endpoint
            .complete(json!([{ "role": "user", "content": text }]))?;
        let mut prompts = parse_lines(&reply);
        prompts.truncate(self.count);
        Ok(prompts)
    }

    fn source(&self) -> String {
        format!("llm:{}@{}", self.endpoint.model, self.endpoint.base_url)
    }
}

/// Go-to templates of the offline instructor (`{}`: the description). They must stay
/// disjoint from the simulator's evaluation templates (a test checks).
pub const TEMPLATES: [&str; 6] = [
    "go to the {}",
    "move to the {}",
    "navigate to the {}",
    "approach the {}",
    "get to the {}",
    "please go over to the {} that is in this room",
];

/// The simulator's evaluation wordings of a simple go-to prompt (`lelan_sim::prompt`, held-out
/// worlds): no training template or paraphrase ([`crate::batch::PARAPHRASES`]) is one of them,
/// so a policy asked in them is asked in words it was not trained on.
pub const EVALUATION_WORDINGS: [&str; 5] = [
    "go toward the {}",
    "head to the {}",
    "drive to the {}",
    "take me to the {}",
    "walk over to the {}",
];

/// The offline default: every template with the description, plus the noun alone ("go to
/// the chair", a prompt with the colours left out).
#[derive(Debug, Clone, Default)]
pub struct TemplateInstructor;

impl Instructor for TemplateInstructor {
    fn instruct(&mut self, description: &str) -> Result<Vec<String>, LabelError> {
        let d = description.trim();
        if d.is_empty() {
            return Err(LabelError::Config("empty description".into()));
        }
        let mut out: Vec<String> = TEMPLATES.iter().map(|t| t.replacen("{}", d, 1)).collect();
        // The noun alone: after the colour words ("white and grey chair" → "chair").
        let noun = noun_of(d);
        if noun != d {
            let noun = noun.split_whitespace().collect::<Vec<_>>().join(" ");
            out.push(TEMPLATES[0].replacen("{}", &noun, 1));
        }
        Ok(out)
    }

    fn source(&self) -> String {
        "templates".into()
    }
}

/// The noun of a description: what follows its last colour word or "and" ("white and grey
/// office chair" → "office chair"); the whole description when it has none, or nothing
/// after it.
pub fn noun_of(description: &str) -> &str {
    let d = description.trim();
    let (mut rest, mut noun) = (d, d);
    while let Some(word) = rest.split_whitespace().next() {
        rest = rest.trim_start()[word.len()..].trim_start();
        if COLOUR_WORDS.contains(&word) || word == "and" {
            noun = rest;
        }
    }
    if noun.is_empty() { d } else { noun }
}

/// Colour words the template instructor knows to drop.
pub const COLOUR_WORDS: [&str; 14] = [
    "red", "orange", "yellow", "green", "blue", "purple", "pink", "brown", "black", "white",
    "grey", "gray", "beige", "silver",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_and_drop_colours() {
        let p = TemplateInstructor
            .instruct("white and grey office chair")
            .expect("prompts");
        assert_eq!(p[0], "go to the white and grey office chair");
        assert_eq!(p.last().map(String::as_str), Some("go to the office chair"));
        assert_eq!(p.len(), TEMPLATES.len() + 1);
        assert_eq!(
            TemplateInstructor.instruct("door").expect("prompts").len(),
            TEMPLATES.len()
        );
        assert!(TemplateInstructor.instruct("  ").is_err());
    }

    #[test]
    fn nouns_drop_colour_words() {
        assert_eq!(noun_of("white and grey office chair"), "office chair");
        assert_eq!(noun_of(" red  chair "), "chair");
        assert_eq!(noun_of("chair"), "chair");
        assert_eq!(noun_of("grey"), "grey");
    }

    #[test]
    fn model_lines_are_cleaned() {
        let got = parse_lines(
            "1. Go to the red chair.\n- \"Head over to the crimson seat\"\n\n* move to the chair",
        );
        assert_eq!(
            got,
            [
                "Go to the red chair",
                "Head over to the crimson seat",
                "move to the chair"
            ]
        );
    }
}
