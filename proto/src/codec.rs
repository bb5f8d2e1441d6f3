//! The one codec for every message: MessagePack maps via serde, versioned, validated.
//!
//! Decoding is total. Bytes from the wire go through four gates, each with its own error:
//! size, version, shape (serde), and the message's own field checks ([`Validate`]).
//! Decoding borrows the input slice, so a header that claims a 4 GB string fails on the
//! missing bytes instead of allocating them.

use serde::Serialize;
use serde::de::DeserializeOwned;

/// Bumped on any incompatible change; a receiver refuses other versions.
pub const PROTOCOL_VERSION: u16 = 1;

/// Largest payload accepted from the wire (a 128×128 JPEG is ~5 KB; a snapshot ~100 KB).
pub const MAX_PAYLOAD_BYTES: usize = 16 * 1024 * 1024;

/// Field-level checks a message runs after it decodes. The error names the field.
pub trait Validate {
    /// `Ok` when every field is within the protocol's limits; otherwise `"field: why"`.
    fn validate(&self) -> Result<(), String>;
}

/// Why bytes from the wire are not a message, one variant per gate of [`decode`]. A receiver
/// counts and skips such a payload; none of these is a reason to stop.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Zero bytes.
    #[error("empty payload")]
    Empty,
    /// More than [`MAX_PAYLOAD_BYTES`]; carries the length.
    #[error("payload of {0} bytes exceeds {MAX_PAYLOAD_BYTES}")]
    TooLarge(usize),
    /// A well-formed map whose `version` is not [`PROTOCOL_VERSION`]: a peer from another build.
    #[error("protocol version {got}, this build speaks {PROTOCOL_VERSION}")]
    WrongVersion {
        /// The version the payload declared.
        got: u64,
    },
    /// Not MessagePack, or not the shape of the expected message.
    #[error("malformed {message}: {reason}")]
    Malformed {
        /// The expected message's type name, e.g. `PlanRequest`.
        message: &'static str,
        /// serde's description of the first mismatch.
        reason: String,
    },
    /// The right shape, but a field broke [`Validate`] (a bad name, a limit, a non-finite pose).
    #[error("invalid {message}: {reason}")]
    Invalid {
        /// The message's type name.
        message: &'static str,
        /// `"field: why"`, from [`Validate::validate`].
        reason: String,
    },
}

/// A message that serde could not write. With this crate's types it cannot happen in
/// practice; it is a value rather than a panic so that a sender's loop can log and carry on.
#[derive(Debug, thiserror::Error)]
#[error("cannot encode {message}: {reason}")]
pub struct EncodeError {
    /// The message's type name.
    pub message: &'static str,
    /// The encoder's reason.
    pub reason: String,
}

/// Encodes a message as a MessagePack map with field names.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, EncodeError> {
    rmp_serde::to_vec_named(msg).map_err(|e| EncodeError { message: short_name::<T>(), reason: e.to_string() })
}

/// Only the version field, read before the full decode so that a message from another
/// protocol version gets the right error rather than a confusing shape error.
#[derive(serde::Deserialize)]
struct VersionProbe {
    version: u64,
}

/// Decodes and validates one message: size, then version, then shape, then [`Validate`],
/// each failure its own [`DecodeError`]. Never panics on peer input.
pub fn decode<T: DeserializeOwned + Validate>(bytes: &[u8]) -> Result<T, DecodeError> {
    let message = short_name::<T>();
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(DecodeError::TooLarge(bytes.len()));
    }
    let malformed = |e: rmp_serde::decode::Error| DecodeError::Malformed { message, reason: e.to_string() };
    let probe: VersionProbe = rmp_serde::from_slice(bytes).map_err(malformed)?;
    if probe.version != PROTOCOL_VERSION as u64 {
        return Err(DecodeError::WrongVersion { got: probe.version });
    }
    let msg: T = rmp_serde::from_slice(bytes).map_err(malformed)?;
    msg.validate().map_err(|reason| DecodeError::Invalid { message, reason })?;
    Ok(msg)
}

fn short_name<T>() -> &'static str {
    let full = std::any::type_name::<T>();
    full.rsplit("::").next().unwrap_or(full)
}
