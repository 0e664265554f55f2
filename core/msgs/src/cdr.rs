//! The encode/decode entry point: ROS 2 CDR with its encapsulation header.

use crate::Message;

/// CDR little-endian representation identifier (plain CDR, as ROS 2 publishes).
const CDR_LE: [u8; 2] = [0x00, 0x01];
/// CDR big-endian representation identifier.
const CDR_BE: [u8; 2] = [0x00, 0x00];
/// Bytes of encapsulation header before the CDR body.
const HEADER_LEN: usize = 4;
/// DDS implementations may pad the body to a multiple of 4 bytes.
const MAX_TRAILING_PADDING: usize = 3;

/// Why a payload could not be encoded (only possible for types CDR cannot express).
#[derive(Debug, thiserror::Error)]
#[error("cannot encode {type_name} as CDR: {reason}")]
pub struct EncodeError {
    /// ROS 2 type name.
    pub type_name: &'static str,
    /// What went wrong.
    pub reason: String,
}

/// Why a payload did not decode as the expected type.
#[derive(Debug, thiserror::Error)]
#[error("payload of {len} bytes is not a valid {type_name}: {kind}")]
pub struct DecodeError {
    /// ROS 2 type name the payload was decoded as.
    pub type_name: &'static str,
    /// Payload length in bytes.
    pub len: usize,
    /// What went wrong.
    pub kind: DecodeErrorKind,
}

/// The kind of [`DecodeError`].
#[derive(Debug, thiserror::Error)]
pub enum DecodeErrorKind {
    /// Shorter than the 4-byte encapsulation header.
    #[error("missing the 4-byte CDR encapsulation header")]
    NoHeader,
    /// An encapsulation other than plain CDR (e.g. XCDR2 or a parameter list).
    #[error("unsupported CDR encapsulation {0:02x?} (expected 00 01 or 00 00)")]
    UnsupportedEncapsulation([u8; 2]),
    /// The body ended early or holds an invalid value.
    #[error("{0}")]
    Body(String),
    /// Bytes left over after the message: usually a different message type.
    #[error("{0} unexpected bytes after the message (wrong type?)")]
    TrailingBytes(usize),
}

/// Serializes `msg` as CDR with its encapsulation header.
pub fn encode<M: Message>(msg: &M) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::new();
    encode_into(msg, &mut out)?;
    Ok(out)
}

/// Serializes `msg` into `out` (cleared first), reusing its allocation.
pub fn encode_into<M: Message>(msg: &M, out: &mut Vec<u8>) -> Result<(), EncodeError> {
    out.clear();
    out.extend_from_slice(&[CDR_LE[0], CDR_LE[1], 0, 0]);
    // Alignment in CDR is relative to the start of the body, and `to_writer` counts from 0.
    cdr_encoding::to_writer::<M, byteorder::LittleEndian, _>(&mut *out, msg).map_err(|e| {
        EncodeError {
            type_name: M::type_name(),
            reason: e.to_string(),
        }
    })
}

/// Deserializes a CDR payload (with encapsulation header) as `M`.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    let err = |kind| DecodeError {
        type_name: M::type_name(),
        len: bytes.len(),
        kind,
    };
    if bytes.len() < HEADER_LEN {
        return Err(err(DecodeErrorKind::NoHeader));
    }
    let body = &bytes[HEADER_LEN..];
    let (msg, used) = match [bytes[0], bytes[1]] {
        CDR_LE => cdr_encoding::from_bytes::<M, byteorder::LittleEndian>(body),
        CDR_BE => cdr_encoding::from_bytes::<M, byteorder::BigEndian>(body),
        other => return Err(err(DecodeErrorKind::UnsupportedEncapsulation(other))),
    }
    .map_err(|e| err(DecodeErrorKind::Body(e.to_string())))?;
    let trailing = body.len().saturating_sub(used);
    if trailing > MAX_TRAILING_PADDING {
        return Err(err(DecodeErrorKind::TrailingBytes(trailing)));
    }
    Ok(msg)
}
