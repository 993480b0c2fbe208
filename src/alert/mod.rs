//! Alerts: rules and their state machine, the email that reports them, and its delivery.
//!
//! - [`rules`]: pure evaluation. Rules, the previous alert states, one epoch's comparisons and
//!   trends in; new states and the transitions between them out. No I/O, no async, no SQL: the
//!   daemon stores what comes out in the epoch's transaction.
//! - [`mail`]: one email per structure and epoch, listing every transition (text and HTML parts,
//!   two inline PNGs), with a stable Message-ID.
//! - [`heartbeat`]: the regular "monitoring is running" email of a structure
//!   (`heartbeat_every`), whose absence tells the operators that alarms cannot reach them.
//! - [`smtp`]: delivery of a built message over SMTP (STARTTLS, implicit TLS or plain to
//!   localhost) or to `.eml` files, with the server's exact reply and a transient/permanent
//!   classification for the notifier's retries.
//!
//! The configuration pieces ([`rules::RuleConfig`], [`mail::Recipients`], [`smtp::SmtpConfig`])
//! are raw serde structs meant to be embedded in the daemon's configuration file; each has a
//! `validate` that turns it into the typed value and names the offending key on error.

pub mod heartbeat;
pub mod mail;
pub mod rules;
pub mod smtp;

use std::time::Duration;

/// A configuration value that does not validate. The message names the key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct ConfigError {
    /// Dotted path of the offending key, e.g. `structure[0].rule[1].min_duration`.
    pub key: String,
    /// Why the value was refused, with the value itself.
    pub reason: String,
}

impl ConfigError {
    /// An error for `key` (already a full dotted path).
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
    }
}

/// Joins a key prefix and a key: `("smtp", "port")` → `smtp.port`; an empty prefix gives `port`.
pub(crate) fn key(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// Parses a duration written as a number and a unit: `500ms`, `30s`, `10m`, `12h`, `14d`, `2w`.
///
/// Only whole numbers: the config is read by people, and `1.5d` is better written `36h`. Units
/// stop at weeks because months and years have no fixed length.
pub fn parse_duration(text: &str) -> Result<Duration, String> {
    let t = text.trim();
    let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    if num.is_empty() {
        return Err(format!(
            "invalid duration {text:?}: expected a whole number and a unit (ms, s, m, h, d, w), e.g. \"30d\""
        ));
    }
    let n: u64 = num
        .parse()
        .map_err(|e| format!("invalid duration {text:?}: {e}"))?;
    let unit_ms: u64 = match unit.trim() {
        "ms" => 1,
        "s" => 1_000,
        "m" | "min" => 60_000,
        "h" => 3_600_000,
        "d" => 86_400_000,
        "w" => 604_800_000,
        other => {
            return Err(format!(
                "invalid duration {text:?}: unknown unit {other:?} (use ms, s, m, h, d or w)"
            ));
        }
    };
    let ms = n
        .checked_mul(unit_ms)
        .ok_or_else(|| format!("invalid duration {text:?}: too large"))?;
    Ok(Duration::from_millis(ms))
}

/// Parses an optional duration key, naming the key on error.
pub(crate) fn parse_duration_key(
    value: Option<&str>,
    prefix: &str,
    name: &str,
) -> Result<Option<Duration>, ConfigError> {
    value
        .map(|v| parse_duration(v).map_err(|r| ConfigError::new(key(prefix, name), r)))
        .transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse_with_units() {
        assert_eq!(parse_duration("500ms"), Ok(Duration::from_millis(500)));
        assert_eq!(parse_duration("30s"), Ok(Duration::from_secs(30)));
        assert_eq!(parse_duration("10m"), Ok(Duration::from_secs(600)));
        assert_eq!(parse_duration("14d"), Ok(Duration::from_secs(14 * 86_400)));
        assert_eq!(parse_duration(" 2w "), Ok(Duration::from_secs(14 * 86_400)));
    }

    #[test]
    fn bad_durations_are_refused_with_the_value() {
        for bad in ["", "d", "30", "1.5d", "30y", "-3d", "99999999999999999999d"] {
            let e = parse_duration(bad).unwrap_err();
            assert!(e.contains(&format!("{bad:?}")), "{e}");
        }
    }

    #[test]
    fn config_errors_name_the_key() {
        let e = parse_duration_key(Some("3x"), "structure[0].rule[1]", "min_duration").unwrap_err();
        assert_eq!(e.key, "structure[0].rule[1].min_duration");
        assert!(
            e.to_string()
                .starts_with("structure[0].rule[1].min_duration: ")
        );
    }
}
