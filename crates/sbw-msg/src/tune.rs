//! The live-tuning request-response layouts of `<prefix>/tune`
//! (docs/tuning.md): a client (`sbw tune`) sends one [`TuneRequest`]; the
//! daemon's tuning thread answers with one [`TuneResponse`] (`ACCEPTED` or
//! `REFUSED` for a set; `ENTRY` for a get) or with one `ENTRY` per key
//! for a list (`index` of `total`).
//!
//! Same rules as the streams: `#[repr(C)]`, fixed-size numbers and
//! NUL-padded UTF-8 byte strings, no implicit padding, a [`crate::VERSION`]
//! field, and type names carrying the version.

use crate::{Field, Message, Scalar, VERSION};
#[cfg(feature = "iceoryx2")]
use iceoryx2_bb_derive_macros::ZeroCopySend;
#[cfg(feature = "iceoryx2")]
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

/// The service suffix: `<prefix>/tune`.
pub const SERVICE: &str = "tune";
/// Bytes of a key (NUL-padded UTF-8).
pub const KEY_LEN: usize = 64;
/// The most values one key takes (the schedule table takes 6).
pub const MAX_VALUES: usize = 8;
/// Bytes of a response's text (NUL-padded UTF-8, cut at a character
/// boundary).
pub const TEXT_LEN: usize = 256;

/// Request operations ([`TuneRequest::op`]).
pub mod op {
    /// Set `key` to `values[..count]`.
    pub const SET: u32 = 1;
    /// Get `key`'s current value, range and step rule.
    pub const GET: u32 = 2;
    /// List every key (one `ENTRY` response per key).
    pub const LIST: u32 = 3;
}

/// Response statuses ([`TuneResponse::status`]).
pub mod status {
    /// The change was applied; `tick` is the first tick that ran it.
    pub const ACCEPTED: u32 = 1;
    /// Refused, nothing applied; `text` says why.
    pub const REFUSED: u32 = 2;
    /// A key's entry (get, list): current values, ranges, steps.
    pub const ENTRY: u32 = 3;
}

/// Service settings, the same for the server and every client.
pub mod settings {
    /// Servers: one daemon per prefix.
    pub const MAX_SERVERS: usize = 1;
    /// Clients at once.
    pub const MAX_CLIENTS: usize = 8;
    /// Requests one client may have in flight.
    pub const MAX_ACTIVE_REQUESTS_PER_CLIENT: usize = 2;
    /// Responses buffered per request: a list's entries fit.
    pub const MAX_RESPONSE_BUFFER: usize = 32;
    /// Nodes per service.
    pub const MAX_NODES: usize = 20;
}

message! {
    /// A tuning request.
    pub struct TuneRequest : "sbw::TuneRequest.v1" {
        /// [`VERSION`]; any other is refused.
        pub version: u32,
        /// [`op`].
        pub op: u32,
        /// How many of `values` are given (set).
        pub count: u32,
        /// Zero.
        pub reserved: u32,
        /// The key (`compensation.k_damp`), NUL-padded UTF-8.
        pub key: [u8; KEY_LEN],
        /// The values (set), `count` of them.
        pub values: [f64; MAX_VALUES],
    }
}

message! {
    /// A tuning response.
    pub struct TuneResponse : "sbw::TuneResponse.v1" {
        /// [`VERSION`].
        pub version: u32,
        /// [`status`].
        pub status: u32,
        /// Accepted: the first tick that ran the new design.
        pub tick: u64,
        /// The design generation in force after the answer.
        pub generation: u32,
        /// How many of the arrays' entries are used.
        pub count: u32,
        /// Entry number (list), from 0.
        pub index: u32,
        /// Responses in this answer (list: the number of keys; else 1).
        pub total: u32,
        /// Least time between two applied changes, ms.
        pub min_interval_ms: f64,
        /// The key, NUL-padded UTF-8.
        pub key: [u8; KEY_LEN],
        /// Current values (after an accepted change: the new ones).
        pub values: [f64; MAX_VALUES],
        /// Lowest allowed value of each.
        pub lo: [f64; MAX_VALUES],
        /// Highest allowed value of each.
        pub hi: [f64; MAX_VALUES],
        /// Largest increase per request of each (`inf`: any).
        pub max_up: [f64; MAX_VALUES],
        /// Largest decrease per request of each (`inf`: any).
        pub max_down: [f64; MAX_VALUES],
        /// Refused: the reason. Entry: the values' names and units.
        pub text: [u8; TEXT_LEN],
    }
}

impl TuneRequest {
    /// A request with the version set.
    pub const fn new(op: u32) -> TuneRequest {
        TuneRequest {
            version: VERSION,
            op,
            count: 0,
            reserved: 0,
            key: [0; KEY_LEN],
            values: [0.0; MAX_VALUES],
        }
    }
}

impl Default for TuneRequest {
    fn default() -> Self {
        TuneRequest::new(0)
    }
}

impl TuneResponse {
    /// A response with the version set, one entry in all (`total`) and
    /// everything else zero.
    pub const fn new(status: u32) -> TuneResponse {
        TuneResponse {
            version: VERSION,
            status,
            tick: 0,
            generation: 0,
            count: 0,
            index: 0,
            total: 1,
            min_interval_ms: 0.0,
            key: [0; KEY_LEN],
            values: [0.0; MAX_VALUES],
            lo: [0.0; MAX_VALUES],
            hi: [0.0; MAX_VALUES],
            max_up: [0.0; MAX_VALUES],
            max_down: [0.0; MAX_VALUES],
            text: [0; TEXT_LEN],
        }
    }
}

impl Default for TuneResponse {
    fn default() -> Self {
        TuneResponse::new(0)
    }
}

/// Writes `s` NUL-padded into `out`, cut at a character boundary if too
/// long; returns whether it fitted.
pub fn put_str(out: &mut [u8], s: &str) -> bool {
    let mut n = s.len().min(out.len());
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    out[..n].copy_from_slice(&s.as_bytes()[..n]);
    out[n..].fill(0);
    n == s.len()
}

/// The string of a NUL-padded field: the bytes before the first NUL (all
/// of them without one), if they are UTF-8.
pub fn get_str(b: &[u8]) -> Result<&str, core::str::Utf8Error> {
    let n = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    core::str::from_utf8(&b[..n])
}

/// The tuning messages, for tests and documentation.
pub const MESSAGES: [(&str, &[Field], usize); 2] = [
    (
        TuneRequest::TYPE_NAME,
        TuneRequest::FIELDS,
        TuneRequest::SIZE,
    ),
    (
        TuneResponse::TYPE_NAME,
        TuneResponse::FIELDS,
        TuneResponse::SIZE,
    ),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fields_tile_without_padding_and_names_carry_the_version() {
        for (name, fields, size) in MESSAGES {
            let mut at = 0;
            for f in fields {
                assert_eq!(f.offset, at, "{name}.{}: padding before it", f.name);
                at += f.size;
            }
            assert_eq!(at, size, "{name}: padding at the end");
            assert_eq!(fields[0].name, "version");
            assert!(name.ends_with(".v1"), "{name}");
        }
        assert_eq!(TuneRequest::SIZE, 144);
        assert_eq!(TuneResponse::SIZE, 680);
        assert_eq!(TuneRequest::default().version, VERSION);
        assert_eq!(TuneResponse::default().version, VERSION);
    }

    #[test]
    fn strings_round_trip_and_cut_at_a_character_boundary() {
        let mut b = [0xffu8; 8];
        assert!(put_str(&mut b, "k_damp"));
        assert_eq!(get_str(&b), Ok("k_damp"));
        // 'é' is two bytes: 7 bytes of "aaaaaaé" would split it
        assert!(!put_str(&mut b, "aaaaaaaé"));
        assert_eq!(get_str(&b), Ok("aaaaaaa"));
        assert!(get_str(&[0xc3, 0x28, 0]).is_err());
        // a full field without a NUL is all key
        assert_eq!(get_str(b"abcdefgh"), Ok("abcdefgh"));
    }
}
