//! Figures for `sbw sim --plot`: PNG (bitmap) or SVG by file extension,
//! drawn with plotters and an embedded DejaVu Sans (no system fonts
//! needed, so a fresh machine renders the same picture).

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

/// Picks one value out of a record.
type Column = fn(&crate::sim::TickRecord) -> f64;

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
        let pts: Vec<(f64, f64)> = s.points.iter().step_by(step).copied().collect();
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
    outs: &[RunOutput],
    f: impl Fn(&crate::sim::TickRecord) -> (f64, f64),
    dashed: bool,
    suffix: &str,
) -> Vec<Series> {
    outs.iter()
        .enumerate()
        .map(|(i, o)| Series {
            label: format!("{}{suffix}", o.spec.name),
            points: o.records.iter().map(&f).collect(),
            color: COLORS[i % COLORS.len()],
            dashed,
        })
        .collect()
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    figure: Figure,
    outs: &[RunOutput],
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let root = root
        .titled(title, ("sans-serif", 24))
        .map_err(|e| e.to_string())?;
    let with_eps = outs.iter().any(|o| o.spec.eps);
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
            let mut s = col(outs, |r| (r.t, r.hand_torque), false, " SBW");
            if with_eps {
                s.extend(col(outs, |r| (r.t, r.eps.driver_torque), true, " EPS"));
            }
            panel(&areas[1], "steering torque", "t [s]", "torque [Nm]", &s)?;
            let mut s = col(
                outs,
                |r| (r.steering_angle.to_degrees(), r.hand_torque),
                false,
                " SBW",
            );
            if with_eps {
                s.extend(col(
                    outs,
                    |r| (r.steering_angle.to_degrees(), r.eps.driver_torque),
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
                |r| (r.t, r.control.road_wheel_target.to_degrees()),
                true,
                " target",
            );
            s.extend(col(
                outs,
                |r| (r.t, r.road.road_wheel_angle.to_degrees()),
                false,
                " road wheel",
            ));
            panel(&areas[0], "road-wheel angle", "t [s]", "angle [deg]", &s)?;
            panel(
                &areas[1],
                "front-axle motor angle",
                "t [s]",
                "angle [deg]",
                &col(outs, |r| (r.t, r.road.motor_angle.to_degrees()), false, ""),
            )?;
            panel(
                &areas[2],
                "front-axle motor current",
                "t [s]",
                "current [A]",
                &col(outs, |r| (r.t, r.road.motor_current), false, ""),
            )?;
        }
        Figure::Terms => {
            let areas = root.split_evenly((2, 3));
            let terms: [(&str, Column); 6] = [
                ("torque map", |r| r.control.terms.tau_map),
                ("front-axle motor torque", |r| r.control.terms.tau_fm),
                ("steering-wheel motor torque", |r| r.control.terms.tau_sm),
                ("damping torque", |r| r.control.terms.tau_damp),
                ("inertia torque", |r| r.control.terms.tau_inertia),
                ("total feedback torque", |r| r.control.terms.tau_total),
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

/// Draws `figure` for the runs into `path` (`.png` or `.svg`).
pub fn plot(path: &Path, title: &str, figure: Figure, outs: &[RunOutput]) -> Result<(), PlotError> {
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
    match path.extension().and_then(|e| e.to_str()) {
        Some("png") => draw(
            BitMapBackend::new(path, (w, h)).into_drawing_area(),
            title,
            figure,
            outs,
        ),
        Some("svg") => draw(
            SVGBackend::new(path, (w, h)).into_drawing_area(),
            title,
            figure,
            outs,
        ),
        other => Err(format!("unknown extension {other:?}: use .png or .svg")),
    }
    .map_err(perr)
}
