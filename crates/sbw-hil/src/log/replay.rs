//! `sbw replay FILE`: rebuilds the controller from a log's designs, starts
//! from its first keyframe, feeds every logged step's inputs and compares
//! every output bit for bit (docs/logging.md, "Replay").

use super::{topic, DesignMessage, KeyframeMessage, StepMessage};
use sbw_control::{Controller, Design};
use std::collections::BTreeMap;

/// What a replay found.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReplayReport {
    /// Steps compared.
    pub compared: u64,
    /// Keyframes whose state was checked against the replayed state.
    pub keyframes_checked: u64,
    /// Designs in the log (generations).
    pub designs: usize,
    /// Steps logged before the first keyframe (not replayable).
    pub skipped_before_keyframe: u64,
    /// Gaps in the log: records its queue dropped (`log_dropped` events;
    /// `records_dropped` in logs of format 1). Replay restarts from the keyframe after each.
    pub gaps: u64,
    /// Steps between a gap and the keyframe after it (not replayable; the
    /// logger writes that keyframe at the first step after a gap, so this
    /// is 0 for logs of this version).
    pub skipped_after_gap: u64,
    /// The first difference, if any.
    pub first_difference: Option<Difference>,
    /// The file ended early (a crash; read up to the last whole chunk).
    pub truncated: Option<String>,
}

/// The first differing value.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Difference {
    /// Tick.
    pub tick: u64,
    /// The signal: `outputs.terms.tau_damp`, or `state.*` at a keyframe.
    pub signal: String,
    /// The logged value.
    pub logged: String,
    /// The replayed value.
    pub replayed: String,
}

/// Why a log could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file did not read.
    #[error("{0}")]
    Io(String),
    /// A message did not decode.
    #[error("{0}")]
    Decode(String),
    /// An override is not a control key.
    #[error("{0}")]
    Override(String),
    /// A design did not build.
    #[error("{0}")]
    Design(String),
    /// The log is of another format version (its `sbw.run` metadata's
    /// `log_format`), or has none: its messages are not this build's.
    #[error(
        "log_format {found}: this sbw replays log_format {} only (docs/logging.md, \"sbw.run\"); \
         replay the log with the sbw version that wrote it",
        super::LOG_FORMAT
    )]
    Format {
        /// What the log says (`none` without an `sbw.run` record).
        found: String,
    },
}

/// The `log_format` of the log `bytes` (its `sbw.run` metadata, written
/// when each file is opened), `None` if it has none. Walks the file's
/// top-level records up to it.
pub fn log_format(bytes: &[u8]) -> Option<String> {
    let reader = mcap::read::LinearReader::new_with_options(
        bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    )
    .ok()?;
    for rec in reader {
        match rec {
            Ok(mcap::records::Record::Metadata(m)) if m.name == super::metadata::RUN => {
                return m.metadata.get("log_format").cloned();
            }
            Err(_) => return None,
            Ok(_) => {}
        }
    }
    None
}

/// Sets `control.a.b = value` overrides on a design's control
/// configuration (keys are `control.<section>.<field>`, as in the daemon
/// configuration).
fn apply_overrides(d: &mut DesignMessage, sets: &[(String, f64)]) -> Result<(), ReplayError> {
    if sets.is_empty() {
        return Ok(());
    }
    let mut v =
        serde_json::to_value(d.control).map_err(|e| ReplayError::Override(e.to_string()))?;
    for (key, value) in sets {
        let Some(rest) = key.strip_prefix("control.") else {
            return Err(ReplayError::Override(format!(
                "--set {key}: only control.* keys can be overridden"
            )));
        };
        let mut at = &mut v;
        for part in rest.split('.') {
            at = at.get_mut(part).ok_or_else(|| {
                ReplayError::Override(format!(
                    "--set {key}: no such key in the control configuration"
                ))
            })?;
        }
        // a number, or an optional number not given (null: the design's
        // default, such as wheel_sync.road_torque_deadband_nm)
        if !(at.is_number() || at.is_null()) {
            return Err(ReplayError::Override(format!(
                "--set {key}: not a number ({at})"
            )));
        }
        *at = serde_json::json!(value);
    }
    d.control = serde_json::from_value(v).map_err(|e| ReplayError::Override(e.to_string()))?;
    Ok(())
}

/// The first path at which two JSON trees differ (numbers bit for bit).
fn first_diff(
    prefix: &str,
    a: &serde_json::Value,
    b: &serde_json::Value,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, va) in x {
                let p = format!("{prefix}.{k}");
                match y.get(k) {
                    Some(vb) => {
                        if let Some(d) = first_diff(&p, va, vb) {
                            return Some(d);
                        }
                    }
                    None => return Some((p, va.to_string(), "missing".into())),
                }
            }
            None
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .enumerate()
            .find_map(|(i, (va, vb))| first_diff(&format!("{prefix}[{i}]"), va, vb)),
        (Value::Number(x), Value::Number(y)) => {
            let same = match (x.as_f64(), y.as_f64()) {
                (Some(p), Some(q)) if x.is_f64() || y.is_f64() => p.to_bits() == q.to_bits(),
                _ => x == y,
            };
            (!same).then(|| (prefix.to_string(), x.to_string(), y.to_string()))
        }
        _ => (a != b).then(|| (prefix.to_string(), a.to_string(), b.to_string())),
    }
}

/// Replays the log `bytes` (the whole file in memory) with the control
/// overrides `sets`.
pub fn replay(bytes: &[u8], sets: &[(String, f64)]) -> Result<ReplayReport, ReplayError> {
    let format = log_format(bytes);
    if format.as_deref() != Some(super::LOG_FORMAT.to_string().as_str()) {
        return Err(ReplayError::Format {
            found: format.unwrap_or_else(|| "none".to_string()),
        });
    }
    let mut designs: BTreeMap<u32, DesignMessage> = BTreeMap::new();
    let mut keyframes: Vec<KeyframeMessage> = Vec::new();
    let mut steps: Vec<StepMessage> = Vec::new();
    // the first tick after each gap (a `log_dropped` event's tick)
    let mut gap_ticks: Vec<u64> = Vec::new();
    let mut truncated = None;
    let stream = mcap::MessageStream::new(bytes).map_err(|e| ReplayError::Io(e.to_string()))?;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                truncated = Some(e.to_string());
                break;
            }
        };
        let dec = |what: &str, e: serde_json::Error| {
            ReplayError::Decode(format!(
                "{what} message at log time {} ns: {e} (a non-finite value is written as null)",
                m.log_time
            ))
        };
        match m.channel.topic.as_str() {
            topic::DESIGN => {
                let mut d: DesignMessage =
                    serde_json::from_slice(&m.data).map_err(|e| dec("design", e))?;
                apply_overrides(&mut d, sets)?;
                designs.insert(d.generation, d);
            }
            topic::KEYFRAME => {
                keyframes.push(serde_json::from_slice(&m.data).map_err(|e| dec("keyframe", e))?)
            }
            topic::STEP => steps.push(serde_json::from_slice(&m.data).map_err(|e| dec("step", e))?),
            topic::EVENTS => {
                let v: serde_json::Value =
                    serde_json::from_slice(&m.data).map_err(|e| dec("event", e))?;
                if v["kind"] == "log_dropped" || v["kind"] == "records_dropped" {
                    if let Some(t) = v["tick"].as_u64() {
                        gap_ticks.push(t);
                    }
                }
            }
            _ => {}
        }
    }
    let mut built: BTreeMap<u32, Design> = BTreeMap::new();
    for (g, d) in &designs {
        let design = Design::new(&d.params, &d.control, d.dt)
            .map_err(|e| ReplayError::Design(format!("design generation {g}: {e}")))?;
        built.insert(*g, design);
    }
    let mut report = ReplayReport {
        compared: 0,
        keyframes_checked: 0,
        designs: designs.len(),
        skipped_before_keyframe: 0,
        gaps: 0,
        skipped_after_gap: 0,
        first_difference: None,
        truncated,
    };
    gap_ticks.sort_unstable();
    let mut gaps = gap_ticks.iter().peekable();
    let mut kf = keyframes.iter().peekable();
    let mut ctrl: Option<(Controller, u32)> = None;
    for s in &steps {
        // records were lost before this step: the state is unknown until
        // the next keyframe
        while gaps.next_if(|t| **t <= s.tick).is_some() {
            ctrl = None;
            report.gaps += 1;
        }
        // keyframes at or before this tick
        while let Some(k) = kf.peek() {
            if k.tick > s.tick {
                break;
            }
            let k = kf.next().expect("peeked");
            match &ctrl {
                None if k.tick == s.tick => {
                    let d = built.get(&k.generation).ok_or_else(|| {
                        ReplayError::Design(format!(
                            "no design generation {} in the log",
                            k.generation
                        ))
                    })?;
                    ctrl = Some((Controller::from_parts(*d, k.state), k.generation));
                }
                Some((c, _)) if k.tick == s.tick => {
                    let a = serde_json::to_value(k.state)
                        .map_err(|e| ReplayError::Decode(e.to_string()))?;
                    let b = serde_json::to_value(*c.state())
                        .map_err(|e| ReplayError::Decode(e.to_string()))?;
                    report.keyframes_checked += 1;
                    if let Some((signal, logged, replayed)) = first_diff("state", &a, &b) {
                        report.first_difference = Some(Difference {
                            tick: k.tick,
                            signal,
                            logged,
                            replayed,
                        });
                        return Ok(report);
                    }
                }
                _ => {}
            }
        }
        let Some((c, g)) = ctrl.as_mut() else {
            if report.gaps > 0 {
                report.skipped_after_gap += 1;
            } else {
                report.skipped_before_keyframe += 1;
            }
            continue;
        };
        if *g != s.generation {
            let d = built.get(&s.generation).ok_or_else(|| {
                ReplayError::Design(format!(
                    "tick {}: no design generation {} in the log",
                    s.tick, s.generation
                ))
            })?;
            c.swap_design(*d).map_err(|e| {
                ReplayError::Design(format!(
                    "tick {}: swapping in generation {}: {e}",
                    s.tick, s.generation
                ))
            })?;
            *g = s.generation;
        }
        let out = c.step(&s.inputs);
        report.compared += 1;
        if out != s.outputs || bits_differ(&out, &s.outputs) {
            let a =
                serde_json::to_value(s.outputs).map_err(|e| ReplayError::Decode(e.to_string()))?;
            let b = serde_json::to_value(out).map_err(|e| ReplayError::Decode(e.to_string()))?;
            let (signal, logged, replayed) = first_diff("outputs", &a, &b).unwrap_or_else(|| {
                (
                    "outputs".into(),
                    format!("{:?}", s.outputs),
                    format!("{out:?}"),
                )
            });
            report.first_difference = Some(Difference {
                tick: s.tick,
                signal,
                logged,
                replayed,
            });
            return Ok(report);
        }
    }
    // gaps after the last step (the run ended behind the writer)
    report.gaps += gaps.count() as u64;
    Ok(report)
}

/// Whether two outputs differ in a bit `==` does not see (-0 and +0).
fn bits_differ(a: &sbw_control::Outputs, b: &sbw_control::Outputs) -> bool {
    match (serde_json::to_value(a), serde_json::to_value(b)) {
        (Ok(x), Ok(y)) => first_diff("", &x, &y).is_some(),
        _ => false,
    }
}

/// Replays the file at `path`.
pub fn replay_file(
    path: &std::path::Path,
    sets: &[(String, f64)],
) -> Result<ReplayReport, ReplayError> {
    let bytes =
        std::fs::read(path).map_err(|e| ReplayError::Io(format!("{}: {e}", path.display())))?;
    replay(&bytes, sets)
}
