//! The independent check of `sbw_msg::schema`: Python's
//! `mcap-ros2-support` (the decoder Foxglove's MCAP tooling uses) builds a
//! CDR decoder from our ros2msg schema text and decodes our bytes; every
//! field must come back with the value we put in, bit for bit (NaN, -0.0,
//! infinities, extreme integers included), and its own encoder must give
//! back our bytes exactly (same header, alignment and padding).
//!
//! The Python comes from `scripts/python-env` (a venv in `target/py-venv`
//! with the pinned packages); a missing Python fails the test, never skips.

use sbw_msg::schema::{cdr_len, encode_cdr, SchemaName, SchemaText};
use sbw_msg::{AngleSample, Field, Kind, Message, StatusSample, TorqueSample};
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// The value planted in field `i` of a message, as the Python script prints
/// it, and its little-endian bytes.
fn planted(i: usize, f: &Field) -> (String, Vec<u8>) {
    match f.kind {
        Kind::U32 => {
            let v = [u32::MAX, 0, 1, 0x8000_0001][i % 4] ^ (i as u32) << 8;
            (v.to_string(), v.to_ne_bytes().to_vec())
        }
        Kind::U64 => {
            let v = [u64::MAX, 1 << 63, 0, 0x0123_4567_89ab_cdef][i % 4] ^ i as u64;
            (v.to_string(), v.to_ne_bytes().to_vec())
        }
        Kind::F64 => {
            let v = [
                f64::NAN,
                -0.0,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::MIN_POSITIVE / 4.0, // subnormal
                -1.375e-3 * i as f64,
                f64::MAX,
                core::f64::consts::PI * i as f64,
            ][i % 8];
            (py_float_hex(v), v.to_ne_bytes().to_vec())
        }
        Kind::Bytes => {
            let v: Vec<u8> = (0..f.size).map(|k| (k * 37 + i) as u8).collect();
            (hex(&v), v)
        }
        // only the tuning messages have arrays; the streams are checked here
        Kind::F64Array => unreachable!("{}: no f64 array in a stream", f.name),
    }
}

/// Python's `float.hex()` of `v`, written independently of the encoder.
fn py_float_hex(v: f64) -> String {
    if v.is_nan() {
        return "nan".into();
    }
    if v.is_infinite() {
        return if v > 0.0 { "inf" } else { "-inf" }.into();
    }
    let bits = v.to_bits();
    let sign = if bits >> 63 == 1 { "-" } else { "" };
    let exp = ((bits >> 52) & 0x7ff) as i64;
    let mant = bits & ((1 << 52) - 1);
    if exp == 0 && mant == 0 {
        return format!("{sign}0x0.0p+0");
    }
    let (lead, e) = if exp == 0 {
        (0, -1022)
    } else {
        (1, exp - 1023)
    };
    let m = format!("{mant:013x}");
    let es = if e >= 0 {
        format!("+{e}")
    } else {
        e.to_string()
    };
    format!("{sign}0x{lead}.{m}p{es}")
}

/// A sample of `M` with every field planted through its layout entry, and
/// the expected "name value" lines.
fn sample<M: Message>() -> (M, Vec<String>) {
    let mut s = M::default();
    let mut want = Vec::new();
    for (i, f) in M::FIELDS.iter().enumerate() {
        let (text, bytes) = planted(i, f);
        assert_eq!(bytes.len(), f.size);
        assert!(f.offset + f.size <= core::mem::size_of::<M>());
        // SAFETY: the range is one plain-number field of `s` (checked above
        // and by sbw-msg's layout tests); any bit pattern is valid for it.
        unsafe {
            core::ptr::copy_nonoverlapping(
                bytes.as_ptr(),
                (&mut s as *mut M).cast::<u8>().add(f.offset),
                f.size,
            );
        }
        want.push(format!("{} {text}", f.name));
    }
    want.push("reencoded same".into());
    (s, want)
}

fn line<M: Message>(s: &M) -> String {
    let mut buf = vec![0u8; cdr_len::<M>() + 16];
    let n = encode_cdr(s, &mut buf).unwrap();
    assert_eq!(n, cdr_len::<M>());
    format!(
        "{}\t{}\t{}\n",
        SchemaName::<M>::new(),
        hex(SchemaText::<M>::new().to_string().as_bytes()),
        hex(&buf[..n])
    )
}

#[test]
fn mcap_ros2_support_decodes_our_cdr_from_our_schema() {
    let (t, want_t) = sample::<TorqueSample>();
    let (a, want_a) = sample::<AngleSample>();
    let (s, want_s) = sample::<StatusSample>();
    // the planting reached the named fields (ties the layout table to the struct)
    assert_eq!(t.version, u32::MAX);
    assert_eq!(a.steering_angle.to_bits(), (-1.375e-3 * 5.0f64).to_bits());
    assert_eq!(s.tick, 2);
    let mut input = String::new();
    input += &line(&t);
    input += &line(&a);
    input += &line(&s);
    // a default sample too (what the daemon sends before the first step)
    input += &line(&AngleSample::default());

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cdr_decode.py");
    let mut child = Command::new(sbw_tests::python())
        .arg(&script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn python");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "cdr_decode.py failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let blocks: Vec<Vec<&str>> = text
        .split("\n\n")
        .filter(|b| !b.trim().is_empty())
        .map(|b| b.lines().collect())
        .collect();
    assert_eq!(blocks.len(), 4, "{text}");
    for (got, want) in blocks.iter().zip([&want_t, &want_a, &want_s]) {
        assert_eq!(got.len(), want.len(), "{text}");
        for (g, w) in got.iter().zip(want.iter()) {
            assert_eq!(g, w);
        }
    }
    let d = &blocks[3];
    assert_eq!(d[0], format!("version {}", sbw_msg::VERSION));
    assert!(d.contains(&"yaw_rate nan"), "{d:?}");
    assert!(d.contains(&"steering_angle 0x0.0p+0"), "{d:?}");
    assert_eq!(*d.last().unwrap(), "reencoded same");
}
