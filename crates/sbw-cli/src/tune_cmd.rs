//! `sbw tune`: the live-tuning client of a running daemon
//! (docs/tuning.md).

use anyhow::Result;
use sbw_hil::tuning::msg::{get_str, status, TuneResponse};
use sbw_hil::tuning::server::{self, ClientError};
use std::path::PathBuf;
use std::process::ExitCode;

use crate::exit;

/// Arguments of `sbw tune`.
#[derive(Debug, clap::Args)]
pub(crate) struct TuneArgs {
    /// The key (`sbw tune --list` lists them). Without values: its current
    /// value, range and step rule.
    #[arg(required_unless_present = "list", conflicts_with = "list")]
    key: Option<String>,
    /// The new value(s): one, or six for `schedule` (the bands' k_feel,
    /// then their max_torque_error).
    #[arg(allow_hyphen_values = true)]
    values: Vec<f64>,
    /// List every key: current values, ranges, step rules.
    #[arg(long)]
    list: bool,
    /// The daemon's service prefix (its `[telemetry] prefix`); default
    /// that of `--config`, else `sbw/default`.
    #[arg(long)]
    prefix: Option<String>,
    /// The daemon's configuration, for its prefix.
    #[arg(long)]
    config: Option<PathBuf>,
    /// How long to wait for the daemon's answer, s.
    #[arg(long, default_value_t = 3.0)]
    timeout: f64,
}

fn fmt_num(v: f64) -> String {
    if v.is_infinite() {
        "any".to_string()
    } else if v != 0.0 && v.abs() < 1e-3 {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

fn entry_line(r: &TuneResponse) -> String {
    let n = (r.count as usize).min(r.values.len());
    let key = get_str(&r.key).unwrap_or("?");
    let list = |a: &[f64]| {
        a[..n]
            .iter()
            .map(|v| fmt_num(*v))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let ranges = (0..n)
        .map(|i| format!("[{}, {}]", fmt_num(r.lo[i]), fmt_num(r.hi[i])))
        .collect::<Vec<_>>()
        .join(" ");
    let steps = (0..n)
        .map(|i| {
            if r.max_up[i] == r.max_down[i] {
                format!("+/-{}", fmt_num(r.max_up[i]))
            } else {
                format!("+{}/-{}", fmt_num(r.max_up[i]), fmt_num(r.max_down[i]))
            }
        })
        .collect::<Vec<_>>()
        .join(" ");
    format!(
        "{key} = {}  range {ranges}  step {steps}  ({})\n",
        list(&r.values),
        get_str(&r.text).unwrap_or("")
    )
}

pub(crate) fn run(a: &TuneArgs) -> Result<ExitCode> {
    if let Err(code) = crate::positive("timeout", a.timeout) {
        return Ok(ExitCode::from(code));
    }
    let prefix = match crate::telemetry_prefix(a.prefix.as_deref(), a.config.as_deref()) {
        Ok(p) => p,
        Err(code) => return Ok(ExitCode::from(code)),
    };
    let req = match (&a.key, a.list) {
        (_, true) => server::list_request(),
        (Some(k), false) if a.values.is_empty() => server::get_request(k),
        (Some(k), false) => server::set_request(k, &a.values),
        (None, false) => {
            eprintln!("error: sbw tune: a KEY or --list is required");
            return Ok(ExitCode::from(exit::USAGE));
        }
    };
    let answers = match server::request(&prefix, &req, a.timeout) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: sbw tune: {e}");
            return Ok(ExitCode::from(match e {
                ClientError::Open(sbw_hil::ipc::TuneOpenError::Absent(_))
                | ClientError::Timeout { .. } => exit::NO_DAEMON,
                _ => exit::RUNTIME,
            }));
        }
    };
    let mut out = String::new();
    let mut code = exit::OK;
    for r in &answers {
        match r.status {
            status::ENTRY => out += &entry_line(r),
            status::ACCEPTED => {
                out += &format!(
                    "accepted: applied at tick {} (design generation {})\n",
                    r.tick, r.generation
                );
                out += &entry_line(r);
            }
            status::REFUSED => {
                eprintln!(
                    "error: sbw tune: refused, nothing applied: {}",
                    get_str(&r.text).unwrap_or("(reason not UTF-8)")
                );
                code = exit::BAD_INPUT;
            }
            s => {
                eprintln!("error: sbw tune: unknown response status {s}");
                code = exit::RUNTIME;
            }
        }
    }
    crate::emit(&out)?;
    Ok(ExitCode::from(code))
}
