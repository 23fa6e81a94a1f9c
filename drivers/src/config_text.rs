//! Helpers for strict TOML configs, shared by the daemon's and the emulator's parsers:
//! errors carry the byte span of the offending value and render as one line
//! `file:line:col: key: message`.

use std::ops::Range;

/// A config problem with the byte span of the offending value, if known.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpannedError {
    pub message: String,
    pub span: Option<Range<usize>>,
}

impl SpannedError {
    pub fn new(message: impl Into<String>, span: Option<Range<usize>>) -> Self {
        Self { message: message.into(), span }
    }
}

/// `line:column` (1-based) of a byte offset in `text`.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let mut offset = offset.min(text.len());
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map_or(before.len(), |p| before.len() - p - 1) + 1;
    (line, col)
}

/// Render an error as one line: `file:line:col: message`.
pub fn render(file: &str, text: &str, e: &SpannedError) -> String {
    match &e.span {
        Some(span) => {
            let (l, c) = line_col(text, span.start);
            format!("{file}:{l}:{c}: {}", e.message)
        }
        None => format!("{file}: {}", e.message),
    }
}

/// A toml deserialisation error as one line with its span. Type and value errors carry no
/// key in toml's message, so the dotted key at the span is put in front.
pub fn from_toml_error(text: &str, e: &toml::de::Error) -> SpannedError {
    let message = e.message().trim().replace('\n', " ");
    let message = match e.span().and_then(|s| key_at(text, s.start)) {
        Some(key) if !message.starts_with("unknown field") => format!("{key}: {message}"),
        _ => message,
    };
    SpannedError::new(message, e.span())
}

/// The dotted key whose value sits at `offset`: the nearest `[table]` or `[[table]]` header
/// above it plus the key before `=` on the value's line, e.g. `daemon.period_us`.
fn key_at(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let start = text.get(..offset)?.rfind('\n').map_or(0, |p| p + 1);
    let (key, _) = text.get(start..)?.lines().next()?.split_once('=')?;
    let key = key.trim();
    if key.is_empty() || key.starts_with('#') || key.starts_with('[') {
        return None;
    }
    let table = text[..start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .and_then(|h| h.trim_start_matches('[').split(']').next())
        .map(str::trim)
        .filter(|t| !t.is_empty());
    Some(match table {
        Some(t) => format!("{t}.{key}"),
        None => key.to_string(),
    })
}

/// A CANopen node id (1..=127) from a spanned TOML integer.
pub fn node_id(key: &str, v: &toml::Spanned<i64>) -> Result<u8, SpannedError> {
    match u8::try_from(*v.get_ref()) {
        Ok(id @ 1..=127) => Ok(id),
        _ => Err(SpannedError::new(format!("{key}: node id {} is out of range 1..=127", v.get_ref()), Some(v.span()))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_the_key_of_a_type_error() {
        let text = "[daemon]\nperiod_us = -1\n";
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct D {
            daemon: P,
        }
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct P {
            period_us: u32,
        }
        let e = toml::from_str::<D>(text).unwrap_err();
        let s = render("x.toml", text, &from_toml_error(text, &e));
        assert!(s.starts_with("x.toml:2:13: daemon.period_us: "), "{s}");
        assert!(!s.contains('\n'));
    }
}
