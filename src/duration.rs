//! Durations on the command line and in `LANET_*` variables: one parser for every duration flag, so
//! that each takes a number with its unit (`30s`, `500ms`, `2m`, `1h 30m`, `1.5s`; humantime's
//! syntax). A bare number is refused rather than read in a unit the reader may not expect.

use std::time::Duration;

/// Parses `text` as a duration (the value parser of every duration flag).
pub fn parse(text: &str) -> Result<Duration, String> {
    let text = text.trim();
    if !text.is_empty() && text.chars().all(|c| c.is_ascii_digit() || c == '.') {
        return Err(format!(
            "{text:?} has no unit: write it as {text}s, {text}ms, {text}m …"
        ));
    }
    humantime::parse_duration(text)
        .map_err(|e| format!("{text:?} is not a duration like 30s, 500ms or 2m ({e})"))
}

#[cfg(test)]
mod tests {
    use super::parse;
    use std::time::Duration;

    #[test]
    fn durations_parse_with_units_and_bad_ones_are_named() {
        assert_eq!(parse("30s"), Ok(Duration::from_secs(30)));
        assert_eq!(parse("500ms"), Ok(Duration::from_millis(500)));
        assert_eq!(parse("2m"), Ok(Duration::from_secs(120)));
        assert_eq!(parse("1.5s"), Ok(Duration::from_millis(1500)));
        assert_eq!(parse("1m 30s"), Ok(Duration::from_secs(90)));
        assert_eq!(parse("0s"), Ok(Duration::ZERO));
        assert!(parse("30").unwrap_err().contains("no unit"));
        assert!(parse("fast").unwrap_err().contains("\"fast\""));
        assert!(parse("3 parsecs").unwrap_err().contains("not a duration"));
    }
}
