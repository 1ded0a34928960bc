//! `sbw bench`: benchmarks that print figures (never asserted in tests).

use anyhow::Result;
use sbw_hil::{runner, scenario::Study};
use std::path::PathBuf;

/// Arguments of `sbw bench`.
#[derive(Debug, clap::Args)]
pub(crate) struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(Debug, clap::Subcommand)]
enum BenchWhat {
    /// Simulation speed: run each scenario of a file `--repeat` times on one
    /// thread and report simulated seconds per wall-clock second.
    Sim {
        /// Scenario file.
        #[arg(default_value = "tests/scenarios/sine_45.toml")]
        scenario: PathBuf,
        /// Repetitions (the best is reported, with the median).
        #[arg(long, default_value_t = 5)]
        repeat: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
}

pub(crate) fn run(a: &BenchArgs) -> Result<()> {
    match &a.what {
        BenchWhat::Sim {
            scenario,
            repeat,
            json,
        } => {
            let study = Study::load(scenario)?;
            let mut rows = Vec::new();
            for spec in &study.runs {
                let mut times = Vec::new();
                for _ in 0..(*repeat).max(1) {
                    let t0 = sbw_hil::clock::Stopwatch::start();
                    let out = runner::run(spec, &study.dir)?;
                    let dt = t0.elapsed_s();
                    core::hint::black_box(&out.records);
                    times.push(dt);
                }
                times.sort_by(f64::total_cmp);
                let best = times[0];
                let median = times[times.len() / 2];
                rows.push(serde_json::json!({
                    "run": spec.name,
                    "simulated_s": spec.duration_s,
                    "period_ms": spec.period_ms,
                    "best_wall_s": best,
                    "median_wall_s": median,
                    "speedup_best": spec.duration_s / best,
                    "speedup_median": spec.duration_s / median,
                    "us_per_tick_median": median / spec.ticks() as f64 * 1e6,
                }));
            }
            if *json {
                crate::emit(&(serde_json::to_string_pretty(&rows)? + "\n"))?;
            } else {
                let mut s = String::new();
                for r in &rows {
                    s.push_str(&format!(
                        "{}: {} s simulated at {} ms; wall best {:.4} s, median {:.4} s; {:.0}x (best) {:.0}x (median) real time; {:.2} us/tick\n",
                        r["run"].as_str().unwrap_or("?"),
                        r["simulated_s"],
                        r["period_ms"],
                        r["best_wall_s"].as_f64().unwrap_or(0.0),
                        r["median_wall_s"].as_f64().unwrap_or(0.0),
                        r["speedup_best"].as_f64().unwrap_or(0.0),
                        r["speedup_median"].as_f64().unwrap_or(0.0),
                        r["us_per_tick_median"].as_f64().unwrap_or(0.0),
                    ));
                }
                crate::emit(&s)?;
            }
            Ok(())
        }
    }
}
