//! `sbw sim`: run a scenario file on the simulated clock.

use anyhow::{Context, Result};
use core::fmt::Write as _;
use sbw_study::{runner, scenario::Study};
use std::path::{Path, PathBuf};

/// Arguments of `sbw sim`.
#[derive(Debug, clap::Args)]
pub(crate) struct SimArgs {
    /// Scenario (study) file, TOML; see docs/scenarios.md.
    scenario: PathBuf,
    /// Write the time series as CSV. With several runs, one file per run:
    /// `NAME_<run>.csv` (then FILE must not be a device or FIFO such as
    /// /dev/stdout: use --run to pick one run). No two outputs may be the
    /// same file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Draw the study's figure (.png or .svg).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
    /// Run only this run of the file.
    #[arg(long)]
    run: Option<String>,
    /// Log each run to MCAP (docs/logging.md), the daemon's format. With
    /// several runs, one file per run: `NAME_<run>.mcap`.
    #[arg(long, value_name = "FILE.mcap")]
    log: Option<PathBuf>,
}

fn csv_path(out: &Path, run: &str, many: bool) -> PathBuf {
    if !many {
        return out.to_path_buf();
    }
    let stem = out.file_stem().and_then(|s| s.to_str()).unwrap_or("run");
    out.with_file_name(format!("{stem}_{run}.csv"))
}

/// A file's identity for comparing outputs: the device and inode of one
/// that exists (two names of one file, a symbolic link, `/dev/stdout` and
/// `/proc/self/fd/1`), else its directory resolved and its name.
#[derive(PartialEq, Eq)]
enum Identity {
    Inode(u64, u64),
    Path(PathBuf),
}

fn identity(p: &Path) -> Identity {
    use std::os::unix::fs::MetadataExt as _;
    if let Ok(m) = std::fs::metadata(p) {
        return Identity::Inode(m.dev(), m.ino());
    }
    let dir = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let dir = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    Identity::Path(dir.join(p.file_name().unwrap_or_default()))
}

/// Every output file of the command (`(flag, path)`), checked before any
/// run: `--plot`'s extension is one it draws; with several runs `--out`
/// and `--log` must be regular files or absent (their per-run names are
/// made from them; a device such as /dev/stdout has none); and no two
/// outputs are one file (they would overwrite each other).
fn outputs(a: &SimArgs, study: &Study) -> Result<Vec<(&'static str, PathBuf)>> {
    let bad = |m: String| crate::coded(crate::exit::BAD_INPUT, m);
    let usage = |m: String| crate::coded(crate::exit::USAGE, m);
    let many = study.runs.len() > 1;
    let mut outs: Vec<(&'static str, PathBuf)> = Vec::new();
    for (flag, path) in [("--out", &a.out), ("--log", &a.log)] {
        let Some(p) = path else { continue };
        if p.as_os_str() == "-" {
            return Err(usage(format!(
                "{flag} -: sbw sim writes files, not `-`: name a file (/dev/stdout for one \
                 run, picked with --run NAME)"
            )));
        }
        if many {
            if let Ok(m) = std::fs::metadata(p) {
                if !m.is_file() {
                    return Err(usage(format!(
                        "{flag} {}: not a regular file, and {} has {} runs, written to one file \
                         each (NAME_<run>.{}): name a file, or pick one run with --run NAME",
                        p.display(),
                        a.scenario.display(),
                        study.runs.len(),
                        if flag == "--out" { "csv" } else { "mcap" }
                    )));
                }
            }
        }
        for spec in &study.runs {
            let q = csv_path(p, &spec.name, many);
            let q = if many && flag == "--log" {
                q.with_extension("mcap")
            } else {
                q
            };
            outs.push((flag, q));
        }
    }
    if let Some(p) = &a.plot {
        sbw_study::plot::format_of(p).map_err(|e| bad(format!("--plot {}: {e}", p.display())))?;
        outs.push(("--plot", p.clone()));
    }
    for (i, (fa, pa)) in outs.iter().enumerate() {
        if let Some((fb, pb)) = outs[..i]
            .iter()
            .find(|(_, pb)| identity(pb) == identity(pa))
        {
            return Err(usage(format!(
                "{fb} {} and {fa} {} are the same file: one would overwrite the other; \
                 give each output its own file",
                pb.display(),
                pa.display()
            )));
        }
    }
    Ok(outs)
}

pub(crate) fn run(a: &SimArgs) -> Result<()> {
    let mut study = Study::load(&a.scenario)?;
    if let Some(name) = &a.run {
        study.runs.retain(|r| &r.name == name);
        if study.runs.is_empty() {
            return Err(crate::coded(
                crate::exit::BAD_INPUT,
                format!("no run named `{name}` in {}", a.scenario.display()),
            ));
        }
        study.expect.clear();
    }
    // every output checked before anything runs or is written
    outputs(a, &study)?;
    let mut outs = Vec::new();
    let many = study.runs.len() > 1;
    for spec in &study.runs {
        let log = a.log.as_ref().map(|p| {
            let p = csv_path(p, &spec.name, many);
            if many {
                p.with_extension("mcap")
            } else {
                p
            }
        });
        let o = runner::run_logged(spec, &study.dir, log.as_deref())?;
        if let Some(l) = &o.log {
            if let Some(e) = &l.error {
                return Err(crate::coded(crate::exit::RUNTIME, format!("log: {e}")));
            }
        }
        outs.push(o);
    }
    if let Some(out) = &a.out {
        for o in &outs {
            let p = csv_path(out, &o.spec.name, many);
            let f = std::fs::File::create(&p).with_context(|| format!("create {}", p.display()))?;
            let mut w = std::io::BufWriter::new(f);
            runner::write_csv(&mut w, &o.records)
                .with_context(|| format!("write {}", p.display()))?;
        }
    }
    if let Some(p) = &a.plot {
        let title = if study.description.is_empty() {
            a.scenario.display().to_string()
        } else {
            study.description.clone()
        };
        sbw_study::plot::plot(p, &title, study.figure, &outs)?;
    }
    let verdicts = runner::check(&study, &outs);
    if a.json {
        let runs: Vec<_> = outs
            .iter()
            .map(|o| {
                serde_json::json!({
                    "name": o.spec.name,
                    "speed_kmh": o.spec.speed_kmh,
                    "mu": o.spec.mu,
                    "controller": o.spec.controller,
                    "compensation": o.spec.compensation,
                    "ticks": o.records.len(),
                    "fault": o.fault,
                    "metrics": o.metrics,
                })
            })
            .collect();
        let v: Vec<_> = verdicts
            .iter()
            .map(|v| serde_json::json!({"expect": v.what, "ok": v.ok, "differs": v.differs}))
            .collect();
        let doc = serde_json::json!({
            "scenario": a.scenario.display().to_string(),
            "description": study.description,
            "runs": runs,
            "expectations": v,
        });
        crate::emit(&(serde_json::to_string_pretty(&doc)? + "\n"))?;
    } else {
        let mut s = String::new();
        let _ = writeln!(s, "{}: {}", a.scenario.display(), study.description);
        for o in &outs {
            let _ = writeln!(
                s,
                "\n== {} ({} km/h, mu {}, {}, compensation {}, {} ticks)",
                o.spec.name,
                o.spec.speed_kmh,
                o.spec.mu,
                o.spec.controller.name(),
                o.spec.compensation,
                o.records.len()
            );
            if let Some(f) = &o.fault {
                let _ = writeln!(
                    s,
                    "  ended at t = {:.3} s in a fault: {} (injected faults: {})",
                    f.t_s,
                    f.reason,
                    o.spec.inject.len()
                );
            }
            for (k, v) in &o.metrics {
                let _ = writeln!(s, "  {k:<34} {v:>12.5}");
            }
        }
        if !verdicts.is_empty() {
            let _ = writeln!(s, "\nexpectations:");
            for v in &verdicts {
                let tag = match (v.ok, &v.differs) {
                    (true, None) => " ok ",
                    (false, None) => "FAIL",
                    (false, Some(_)) => "DIFF",
                    (true, Some(_)) => "HOLDS?",
                };
                let _ = writeln!(s, "  [{tag}] {}", v.what);
                if let Some(why) = &v.differs {
                    let _ = writeln!(s, "         known difference: {why}");
                }
            }
        }
        crate::emit(&s)?;
    }
    let failed = verdicts.iter().filter(|v| v.fails()).count();
    if failed > 0 {
        return Err(crate::coded(
            crate::exit::CHECK_FAILED,
            format!("{failed} expectation(s) failed"),
        ));
    }
    Ok(())
}
