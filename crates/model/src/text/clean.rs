//! Text cleaning before BPE, as OpenAI's `basic_clean` + `whitespace_clean`: the `ftfy.fix_text`
//! fixers that apply to prompts, `html.unescape` twice, whitespace collapsed, lower-cased.
//!
//! Ported ftfy fixers: terminal escapes removed, Latin ligatures split, full-width characters
//! narrowed, curly quotes straightened, line breaks unified, control characters removed, NFC.
//! Not ported: ftfy's mojibake repair (`fix_encoding`, re-decoding text that went through the
//! wrong code page); such text tokenizes as it is. HTML entities: numeric ones and the named
//! entities of [`NAMED_ENTITIES`] (Python knows all 2 231 of HTML5).

use unicode_normalization::UnicodeNormalization;

/// Named HTML entities we unescape (the common ones; all others are left as written).
pub const NAMED_ENTITIES: &[(&str, char)] = &[
    ("amp", '&'),
    ("lt", '<'),
    ("gt", '>'),
    ("quot", '"'),
    ("apos", '\''),
    ("nbsp", '\u{a0}'),
    ("copy", '©'),
    ("reg", '®'),
    ("trade", '™'),
    ("deg", '°'),
    ("plusmn", '±'),
    ("times", '×'),
    ("divide", '÷'),
    ("micro", 'µ'),
    ("para", '¶'),
    ("sect", '§'),
    ("middot", '·'),
    ("bull", '•'),
    ("hellip", '…'),
    ("ndash", '–'),
    ("mdash", '—'),
    ("lsquo", '‘'),
    ("rsquo", '’'),
    ("sbquo", '‚'),
    ("ldquo", '“'),
    ("rdquo", '”'),
    ("bdquo", '„'),
    ("laquo", '«'),
    ("raquo", '»'),
    ("euro", '€'),
    ("pound", '£'),
    ("yen", '¥'),
    ("cent", '¢'),
    ("iexcl", '¡'),
    ("iquest", '¿'),
    ("frac12", '½'),
    ("frac14", '¼'),
    ("frac34", '¾'),
    ("sup2", '²'),
    ("sup3", '³'),
    ("agrave", 'à'),
    ("aacute", 'á'),
    ("acirc", 'â'),
    ("atilde", 'ã'),
    ("auml", 'ä'),
    ("aring", 'å'),
    ("aelig", 'æ'),
    ("ccedil", 'ç'),
    ("egrave", 'è'),
    ("eacute", 'é'),
    ("ecirc", 'ê'),
    ("euml", 'ë'),
    ("igrave", 'ì'),
    ("iacute", 'í'),
    ("icirc", 'î'),
    ("iuml", 'ï'),
    ("ntilde", 'ñ'),
    ("ograve", 'ò'),
    ("oacute", 'ó'),
    ("ocirc", 'ô'),
    ("otilde", 'õ'),
    ("ouml", 'ö'),
    ("oslash", 'ø'),
    ("ugrave", 'ù'),
    ("uacute", 'ú'),
    ("ucirc", 'û'),
    ("uuml", 'ü'),
    ("yacute", 'ý'),
    ("yuml", 'ÿ'),
    ("szlig", 'ß'),
    ("Agrave", 'À'),
    ("Aacute", 'Á'),
    ("Acirc", 'Â'),
    ("Auml", 'Ä'),
    ("Aring", 'Å'),
    ("Ccedil", 'Ç'),
    ("Egrave", 'È'),
    ("Eacute", 'É'),
    ("Ntilde", 'Ñ'),
    ("Ouml", 'Ö'),
    ("Uuml", 'Ü'),
    ("Oslash", 'Ø'),
    ("AElig", 'Æ'),
];

/// Python's `html.unescape` for numeric entities and `NAMED_ENTITIES` (with `;`).
pub fn html_unescape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(amp) = rest.find('&') {
        out.push_str(&rest[..amp]);
        rest = &rest[amp..];
        let end = rest[1..]
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '#'))
            .map(|i| i + 1);
        let (body, consumed) = match end {
            Some(e) if rest[e..].starts_with(';') => (&rest[1..e], e + 1),
            Some(e) if rest[1..e].starts_with('#') => (&rest[1..e], e),
            None if rest[1..].starts_with('#') => (&rest[1..], rest.len()),
            _ => ("", 0),
        };
        let decoded = if let Some(num) = body.strip_prefix('#') {
            let value = match num.strip_prefix(['x', 'X']) {
                Some(hex) => u32::from_str_radix(hex, 16).ok(),
                None => num.parse::<u32>().ok(),
            };
            // Python maps 0 and invalid code points to U+FFFD.
            value.map(|v| {
                char::from_u32(v)
                    .filter(|&c| c != '\0')
                    .unwrap_or('\u{fffd}')
            })
        } else {
            NAMED_ENTITIES
                .iter()
                .find(|(name, _)| *name == body)
                .map(|(_, c)| *c)
        };
        match decoded {
            Some(c) if consumed > 0 => {
                out.push(c);
                rest = &rest[consumed..];
            }
            _ => {
                out.push('&');
                rest = &rest[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

/// The ftfy `fix_text` steps that matter for prompts (see the module docs).
pub fn fix_text(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            // Terminal escape sequences (ESC [ … letter).
            '\u{1b}' if chars.peek() == Some(&'[') => {
                chars.next();
                for d in chars.by_ref() {
                    if d.is_ascii_alphabetic() {
                        break;
                    }
                }
            }
            '\r' => {
                if chars.peek() == Some(&'\n') {
                    chars.next();
                }
                out.push('\n');
            }
            '\u{2028}' | '\u{2029}' | '\u{85}' => out.push('\n'),
            '‘' | '’' | '‚' | '‛' => out.push('\''),
            '“' | '”' | '„' | '‟' => out.push('"'),
            'ﬀ' => out.push_str("ff"),
            'ﬁ' => out.push_str("fi"),
            'ﬂ' => out.push_str("fl"),
            'ﬃ' => out.push_str("ffi"),
            'ﬄ' => out.push_str("ffl"),
            'ﬅ' | 'ﬆ' => out.push_str("st"),
            '\u{3000}' => out.push(' '),
            '\u{ff01}'..='\u{ff5e}' => out.push(char::from_u32(c as u32 - 0xfee0).unwrap_or(c)),
            c if c.is_control() && !matches!(c, '\t' | '\n' | '\u{0c}') => {}
            c => out.push(c),
        }
    }
    out.nfc().collect()
}

/// `whitespace_clean(basic_clean(text)).lower()` of OpenAI's tokenizer.
pub fn clean(text: &str) -> String {
    let text = html_unescape(&html_unescape(&fix_text(text)));
    let collapsed: Vec<&str> = text.split_whitespace().collect();
    collapsed.join(" ").to_lowercase()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleaning_matches_python() {
        assert_eq!(clean("  Go to the  RED\tchair\n"), "go to the red chair");
        assert_eq!(
            clean("the &amp;amp; sign &#233; &#x41; &bogus; & x"),
            "the & sign é a &bogus; & x"
        );
        assert_eq!(
            clean("“curly” ‘quotes’ ﬁne ＡＢＣ"),
            "\"curly\" 'quotes' fine abc"
        );
        assert_eq!(clean("fine\u{a0}print"), "fine print");
        // NFC: e + combining acute → é.
        assert_eq!(clean("cafe\u{301}"), "café");
    }
}
