//! `sbw replay FILE`: the log's controller inputs through the current
//! controller, every output compared bit for bit (docs/logging.md).

use anyhow::Result;
use std::path::PathBuf;

/// Arguments of `sbw replay`.
#[derive(Debug, clap::Args)]
pub(crate) struct ReplayArgs {
    /// The MCAP log (`sbw daemon --log`, `sbw sim --log`).
    file: PathBuf,
    /// Override a control value of every logged design before replaying
    /// (`control.<section>.<field>=VALUE`; repeatable): a replay that
    /// should then differ.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(a: &ReplayArgs) -> Result<()> {
    let mut sets = Vec::new();
    for s in &a.set {
        let Some((k, v)) = s.split_once('=') else {
            return Err(crate::coded(
                crate::exit::USAGE,
                format!("--set {s}: expected KEY=VALUE"),
            ));
        };
        let v: f64 = v.trim().parse().map_err(|_| {
            crate::coded(
                crate::exit::BAD_INPUT,
                format!("--set {s}: value {v:?} is not a number"),
            )
        })?;
        sets.push((k.trim().to_string(), v));
    }
    let r = sbw_hil::log::replay::replay_file(&a.file, &sets).map_err(|e| {
        let code = match e {
            sbw_hil::log::replay::ReplayError::Io(_) => crate::exit::RUNTIME,
            _ => crate::exit::BAD_INPUT,
        };
        crate::coded(code, format!("{}: {e}", a.file.display()))
    })?;
    if a.json {
        crate::emit(&(serde_json::to_string_pretty(&r)? + "\n"))?;
    } else {
        let mut s = format!(
            "{}: {} steps compared, {} keyframes checked, {} design(s)",
            a.file.display(),
            r.compared,
            r.keyframes_checked,
            r.designs
        );
        if r.skipped_before_keyframe > 0 {
            s += &format!(
                ", {} steps before the first keyframe",
                r.skipped_before_keyframe
            );
        }
        if r.gaps > 0 {
            s += &format!(
                ", {} gap(s) where the log lost records (replayed from the keyframe after each; {} steps skipped)",
                r.gaps, r.skipped_after_gap
            );
        }
        if let Some(t) = &r.truncated {
            s += &format!("; the file ends early ({t}): replayed up to there");
        }
        match &r.first_difference {
            None => s += "; bit-exact\n",
            Some(d) => {
                s += &format!(
                    "\nDIFFERS at tick {}: {} logged {} replayed {}\n",
                    d.tick, d.signal, d.logged, d.replayed
                )
            }
        }
        crate::emit(&s)?;
    }
    if let Some(d) = &r.first_difference {
        return Err(crate::coded(
            crate::exit::REPLAY_DIFFERS,
            format!("replay differs at tick {}: {}", d.tick, d.signal),
        ));
    }
    if r.compared == 0 {
        return Err(crate::coded(
            crate::exit::REPLAY_DIFFERS,
            "no step replayed (no keyframe, or no controller steps in the log)",
        ));
    }
    Ok(())
}
