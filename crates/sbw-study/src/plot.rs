//! Figures for `sbw sim --plot` and `sbw log plot`: PNG (bitmap) or SVG
//! by file extension, drawn with plotters and an embedded DejaVu Sans (no
//! system fonts needed, so a fresh machine renders the same picture). Both
//! draw [`PlotRun`]s through the same [`plot_runs`]: a simulated run's
//! rows come from its records ([`PlotRow::of`]), a log's from its torque,
//! angle and step messages.

use crate::{runner::RunOutput, scenario::Figure};
use plotters::prelude::*;
use std::path::Path;

/// Why a plot failed.
#[derive(Debug, thiserror::Error)]
#[error("plot {path}: {message}")]
pub struct PlotError {
    /// Output file.
    pub path: String,
    /// What went wrong.
    pub message: String,
}

/// Picks one value out of a row.
type Column = fn(&PlotRow) -> f64;

/// What the figures plot of one tick (angles in rad; NaN: not known at
/// this tick, left out of the line).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotRow {
    /// Time, s.
    pub t: f64,
    /// Steering-wheel angle, rad.
    pub steering_angle: f64,
    /// The steering torque: the driver's hand torque of a simulated run,
    /// the feedback torque `tau_total` of a log, Nm.
    pub steering_torque: f64,
    /// The EPS reference's driver torque, Nm.
    pub eps_torque: f64,
    /// Road-wheel angle target, rad.
    pub road_wheel_target: f64,
    /// Road-wheel angle, rad.
    pub road_wheel_angle: f64,
    /// Front-axle motor angle, rad.
    pub motor_angle: f64,
    /// Front-axle motor current, A.
    pub motor_current: f64,
    /// tau_map, tau_fm, tau_sm, tau_damp, tau_inertia, tau_total, Nm.
    pub terms: [f64; 6],
}

impl PlotRow {
    /// The row of a simulated run's record (the plant's true angles and
    /// current, the driver's hand torque).
    pub fn of(r: &crate::sim::TickRecord) -> PlotRow {
        let c = &r.control.terms;
        PlotRow {
            t: r.t,
            steering_angle: r.steering_angle,
            steering_torque: r.hand_torque,
            eps_torque: r.eps.driver_torque,
            road_wheel_target: r.control.road_wheel_target,
            road_wheel_angle: r.road.road_wheel_angle,
            motor_angle: r.road.motor_angle,
            motor_current: r.road.motor_current,
            terms: [
                c.tau_map,
                c.tau_fm,
                c.tau_sm,
                c.tau_damp,
                c.tau_inertia,
                c.tau_total,
            ],
        }
    }
}

/// One run of a figure: its legend name, whether it has the EPS
/// reference, its rows.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotRun {
    /// Legend name.
    pub name: String,
    /// Plot the EPS reference's torque beside it.
    pub eps: bool,
    /// One row per tick.
    pub rows: Vec<PlotRow>,
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

struct Series {
    label: String,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    dashed: bool,
}

fn bounds(series: &[Series]) -> (f64, f64, f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for s in series {
        for &(x, y) in &s.points {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
    }
    if x0 > x1 {
        return (0.0, 1.0, -1.0, 1.0);
    }
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    (x0, x1.max(x0 + 1e-9), y0 - pad, y1 + pad)
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    xl: &str,
    yl: &str,
    series: &[Series],
) -> Result<(), String> {
    let (x0, x1, y0, y1) = bounds(series);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(xl)
        .y_desc(yl)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| e.to_string())?;
    for s in series {
        let color = s.color;
        // thin the series to at most ~2000 points for drawing
        let step = (s.points.len() / 2000).max(1);
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .step_by(step)
            .copied()
            .collect();
        let anno = if s.dashed {
            chart
                .draw_series(DashedLineSeries::new(pts, 6, 4, color.stroke_width(2)))
                .map_err(|e| e.to_string())?
        } else {
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                .map_err(|e| e.to_string())?
        };
        let dashed = s.dashed;
        anno.label(s.label.clone()).legend(move |(x, y)| {
            // a dashed series gets a short swatch, a solid one a long one
            let end = if dashed { x + 7 } else { x + 18 };
            PathElement::new(
                vec![(x, y), (end, y)],
                color.stroke_width(if dashed { 3 } else { 2 }),
            )
        });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(())
}

fn col(
    outs: &[PlotRun],
    f: impl Fn(&PlotRow) -> (f64, f64),
    dashed: bool,
    suffix: &str,
) -> Vec<Series> {
    outs.iter()
        .enumerate()
        .map(|(i, o)| Series {
            label: format!("{}{suffix}", o.name),
            points: o.rows.iter().map(&f).collect(),
            color: COLORS[i % COLORS.len()],
            dashed,
        })
        .collect()
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    figure: Figure,
    outs: &[PlotRun],
    torque_title: &str,
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let root = root
        .titled(title, ("sans-serif", 24))
        .map_err(|e| e.to_string())?;
    let with_eps = outs.iter().any(|o| o.eps);
    match figure {
        Figure::TorqueAngle => {
            let areas = root.split_evenly((1, 3));
            panel(
                &areas[0],
                "steering-wheel angle",
                "t [s]",
                "angle [deg]",
                &col(outs, |r| (r.t, r.steering_angle.to_degrees()), false, ""),
            )?;
            let mut s = col(outs, |r| (r.t, r.steering_torque), false, " SBW");
            if with_eps {
                s.extend(col(outs, |r| (r.t, r.eps_torque), true, " EPS"));
            }
            panel(&areas[1], torque_title, "t [s]", "torque [Nm]", &s)?;
            let mut s = col(
                outs,
                |r| (r.steering_angle.to_degrees(), r.steering_torque),
                false,
                " SBW",
            );
            if with_eps {
                s.extend(col(
                    outs,
                    |r| (r.steering_angle.to_degrees(), r.eps_torque),
                    true,
                    " EPS",
                ));
            }
            panel(
                &areas[2],
                "torque against angle",
                "angle [deg]",
                "torque [Nm]",
                &s,
            )?;
        }
        Figure::WheelSync => {
            let areas = root.split_evenly((1, 3));
            let mut s = col(
                outs,
                |r| (r.t, r.road_wheel_target.to_degrees()),
                true,
                " target",
            );
            s.extend(col(
                outs,
                |r| (r.t, r.road_wheel_angle.to_degrees()),
                false,
                " road wheel",
            ));
            panel(&areas[0], "road-wheel angle", "t [s]", "angle [deg]", &s)?;
            panel(
                &areas[1],
                "front-axle motor angle",
                "t [s]",
                "angle [deg]",
                &col(outs, |r| (r.t, r.motor_angle.to_degrees()), false, ""),
            )?;
            panel(
                &areas[2],
                "front-axle motor current",
                "t [s]",
                "current [A]",
                &col(outs, |r| (r.t, r.motor_current), false, ""),
            )?;
        }
        Figure::Terms => {
            let areas = root.split_evenly((2, 3));
            let terms: [(&str, Column); 6] = [
                ("torque map", |r| r.terms[0]),
                ("front-axle motor torque", |r| r.terms[1]),
                ("steering-wheel motor torque", |r| r.terms[2]),
                ("damping torque", |r| r.terms[3]),
                ("inertia torque", |r| r.terms[4]),
                ("total feedback torque", |r| r.terms[5]),
            ];
            for (a, (name, f)) in areas.iter().zip(terms) {
                panel(
                    a,
                    name,
                    "t [s]",
                    "torque [Nm]",
                    &col(outs, |r| (r.t, f(r)), false, ""),
                )?;
            }
        }
    }
    root.present().map_err(|e| e.to_string())?;
    Ok(())
}

static FONT: std::sync::Once = std::sync::Once::new();

/// Draws `figure` for the simulated runs into `path` (`.png` or `.svg`).
pub fn plot(path: &Path, title: &str, figure: Figure, outs: &[RunOutput]) -> Result<(), PlotError> {
    let runs: Vec<PlotRun> = outs
        .iter()
        .map(|o| PlotRun {
            name: o.spec.name.clone(),
            eps: o.spec.eps,
            rows: o.records.iter().map(PlotRow::of).collect(),
        })
        .collect();
    plot_runs(path, title, figure, &runs, "steering torque")
}

/// Draws `figure` for `runs` into `path` (`.png` or `.svg`);
/// `torque_title` names the torque-against-time panel (what
/// `steering_torque` is).
pub fn plot_runs(
    path: &Path,
    title: &str,
    figure: Figure,
    runs: &[PlotRun],
    torque_title: &str,
) -> Result<(), PlotError> {
    let perr = |message: String| PlotError {
        path: path.display().to_string(),
        message,
    };
    FONT.call_once(|| {
        // A failure here shows up as a text-rendering error below.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
    let (w, h) = match figure {
        Figure::Terms => (1500, 900),
        _ => (1800, 560),
    };
    let format = format_of(path).map_err(perr)?;
    // the file is created here, so that a path that cannot be written is
    // said in words (the image backend reports it only in Rust's debug form)
    std::fs::File::create(path).map_err(|e| perr(format!("cannot create the file: {e}")))?;
    match format {
        Format::Png => draw(
            BitMapBackend::new(path, (w, h)).into_drawing_area(),
            title,
            figure,
            runs,
            torque_title,
        ),
        Format::Svg => draw(
            SVGBackend::new(path, (w, h)).into_drawing_area(),
            title,
            figure,
            runs,
            torque_title,
        ),
    }
    .map_err(perr)
}

/// An image format `plot_runs` draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// A PNG bitmap.
    Png,
    /// An SVG drawing.
    Svg,
}

/// The format of `path` by its extension, in any case (`.png`, `.PNG`,
/// `.svg`), else why not (the extension named, never in Rust's debug form).
pub fn format_of(path: &Path) -> Result<Format, String> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    match ext.as_deref() {
        Some("png") => Ok(Format::Png),
        Some("svg") => Ok(Format::Svg),
        Some(other) => Err(format!(
            "extension `.{other}` is not an image format sbw draws: expected .png or .svg"
        )),
        None => Err("no extension: expected a file name ending in .png or .svg".to_string()),
    }
}
