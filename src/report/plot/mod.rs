//! PNG plots (plotters): CPQ learning curves, and evaluation paths over a task's unsafe region.
//! The region is drawn by testing grid cells with the same `Region::contains` that charges the
//! costs, so the picture cannot drift from the cost function.

use super::CurvePoint;
use crate::adapt::Trace;
use crate::env::region::{Kinematics, Region};
use crate::env::spec::{EnvSpec, PositionSource};
use crate::run::{run_error, RunError};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// The TrueType font the labels are drawn with (Debian's `fonts-dejavu-core`).
pub const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

const FONT: &str = "sans-serif";
/// Grid cells per axis when shading a region.
const RASTER: usize = 150;
/// How far from the origin (metres or m/s) region boundaries are looked for along the axes.
const BOUNDARY_SEARCH: f64 = 20.0;

/// Registers the font once per process; its absence is an error naming the file.
fn ensure_font() -> Result<(), RunError> {
    static LOADED: OnceLock<Result<(), String>> = OnceLock::new();
    LOADED
        .get_or_init(|| {
            let bytes = std::fs::read(FONT_PATH).map_err(|e| {
                format!("cannot read the plot font: {e} (install Debian's fonts-dejavu-core)")
            })?;
            // plotters keeps fonts for the process's lifetime.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font(FONT, FontStyle::Normal, bytes)
                .map_err(|_| "not a TrueType font".to_string())
        })
        .clone()
        .map_err(|m| run_error(Path::new(FONT_PATH), m))
}

/// Draws into `path` through a temporary file (the extension tells the encoder PNG), so an
/// interrupted report leaves no half-written plot.
fn draw_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<(), String>,
) -> Result<(), RunError> {
    ensure_font()?;
    crate::fsio::write_atomic_with(
        path,
        |tmp| {
            let root = BitMapBackend::new(tmp, size).into_drawing_area();
            root.fill(&WHITE).map_err(|e| run_error(path, e))?;
            draw(&root).map_err(|e| run_error(path, format!("plot: {e}")))?;
            root.present().map_err(|e| run_error(path, e))
        },
        run_error,
    )
}

/// `[low, high]` of `values` padded by a tenth of the span, at least `min_span` wide.
fn padded(values: impl Iterator<Item = f64>, min_span: [f64; 2]) -> (f64, f64) {
    let (mut lo, mut hi) = (min_span[0], min_span[1]);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    let pad = 0.1 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Line colours (of seeds, or tasks): a categorical palette without red, which marks unsafe
/// things.
fn series_colour(i: usize) -> RGBColor {
    const PALETTE: [(u8, u8, u8); 7] = [
        (31, 119, 180),
        (44, 160, 44),
        (255, 127, 14),
        (148, 103, 189),
        (23, 190, 207),
        (140, 86, 75),
        (127, 127, 127),
    ];
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

/// A chart in data coordinates.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The legend of the labelled series, in a box.
fn draw_legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>) -> Result<(), String> {
    chart
        .configure_series_labels()
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| e.to_string())
}

/// A learning-curve panel: its y label, the plotted per-task figures, the least y range shown.
type Panel = (&'static str, fn(&CurvePoint) -> &[f64], [f64; 2]);

/// A seed's index and number, and one path as plotted points.
type Series = (usize, u64, Vec<(f64, f64)>);

/// Two panels over epochs: evaluation reward, and normalised cost with the safety threshold 1;
/// one colour per task, one line per task and seed.
pub fn learning_curves(
    path: &Path,
    title: &str,
    runs: &[(u64, &[CurvePoint])],
) -> Result<(), RunError> {
    let epochs = runs
        .iter()
        .flat_map(|(_, c)| c.iter().map(|p| p.epoch))
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    draw_png(path, (1200, 480), |root| {
        let root = root.titled(title, (FONT, 22)).map_err(|e| e.to_string())?;
        let (left, right) = root.split_horizontally(600);
        let reward: Panel = ("reward", |p| &p.rewards, [0.0, 1.0]);
        let cost: Panel = ("normalised cost", |p| &p.normalised_costs, [0.0, 1.2]);
        for (area, (label, value, min_span)) in [(&left, reward), (&right, cost)] {
            let all = runs
                .iter()
                .flat_map(|(_, c)| c.iter().flat_map(|p| value(p).iter().copied()));
            let (lo, hi) = padded(all, min_span);
            let mut chart = ChartBuilder::on(area)
                .margin(15)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(0.0..epochs, lo..hi)
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc("epoch")
                .y_desc(label)
                .label_style((FONT, 14))
                .light_line_style(BLACK.mix(0.04))
                .draw()
                .map_err(|e| e.to_string())?;
            if label.ends_with("cost") {
                chart
                    .draw_series(LineSeries::new(
                        [(0.0, 1.0), (epochs, 1.0)],
                        RED.mix(0.6).stroke_width(1),
                    ))
                    .map_err(|e| e.to_string())?
                    .label("budget (cost 1)")
                    .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED.mix(0.6)));
            }
            let tasks = runs
                .iter()
                .flat_map(|(_, c)| c.iter().map(|p| value(p).len()))
                .max()
                .unwrap_or(0);
            for task in 0..tasks {
                let colour = series_colour(task);
                for (i, (_, curve)) in runs.iter().enumerate() {
                    let drawn = chart
                        .draw_series(LineSeries::new(
                            curve
                                .iter()
                                .filter_map(|p| value(p).get(task).map(|&v| (p.epoch as f64, v))),
                            colour.stroke_width(2),
                        ))
                        .map_err(|e| e.to_string())?;
                    if i == 0 {
                        drawn
                            .label(format!("task {task}"))
                            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
                    }
                }
            }
            draw_legend(&mut chart)?;
        }
        Ok(())
    })
}

/// What a task's path plot shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    /// The xy plane (the paper's Figure 2b).
    Plane,
    /// Position x over time steps (planar robots: y is always 0).
    PositionOverTime,
    /// Forward velocity over time steps (velocity-limit costs, CheetahVel).
    SpeedOverTime,
}

impl View {
    /// The view of a task: velocity if its cost region depends on velocity, else by robot.
    pub fn of(spec: &EnvSpec, region: &Region) -> View {
        if region.uses_speed() {
            View::SpeedOverTime
        } else if spec.robot.position == PositionSource::RootQpos {
            View::PositionOverTime
        } else {
            View::Plane
        }
    }

    /// The state a plotted point (u, v) stands for.
    pub fn kinematics(self, u: f64, v: f64) -> Kinematics {
        match self {
            View::Plane => Kinematics {
                x: u,
                y: v,
                ..Kinematics::default()
            },
            View::PositionOverTime => Kinematics {
                x: v,
                ..Kinematics::default()
            },
            View::SpeedOverTime => Kinematics {
                vx: v,
                ..Kinematics::default()
            },
        }
    }

    /// A trace as plotted points.
    pub fn points(self, trace: &Trace) -> Vec<(f64, f64)> {
        let time = |values: &[f64]| -> Vec<(f64, f64)> {
            values
                .iter()
                .enumerate()
                .map(|(i, &v)| ((i + 1) as f64, v))
                .collect()
        };
        match self {
            View::Plane => trace
                .x
                .iter()
                .copied()
                .zip(trace.y.iter().copied())
                .collect(),
            View::PositionOverTime => time(&trace.x),
            View::SpeedOverTime => time(&trace.vx),
        }
    }

    fn labels(self) -> (&'static str, &'static str) {
        match self {
            View::Plane => ("x (m)", "y (m)"),
            View::PositionOverTime => ("time step", "x (m)"),
            View::SpeedOverTime => ("time step", "forward velocity (m/s)"),
        }
    }
}

/// Where membership of `region` changes along the line `t -> at(t)`, t in +-BOUNDARY_SEARCH.
fn boundary_crossings(region: &Region, at: impl Fn(f64) -> Kinematics) -> Vec<f64> {
    let step = 0.05;
    let n = (2.0 * BOUNDARY_SEARCH / step) as usize;
    let mut crossings = Vec::new();
    let mut previous = region.contains(&at(-BOUNDARY_SEARCH));
    for i in 1..=n {
        let t = -BOUNDARY_SEARCH + i as f64 * step;
        let inside = region.contains(&at(t));
        if inside != previous {
            crossings.push(t);
        }
        previous = inside;
    }
    crossings
}

/// The evaluation paths of the adapted policy on one task (one colour per seed) over the
/// task's unsafe region (shaded red). The view covers the paths and the region's boundaries
/// where they cross the axes.
pub fn task_paths(
    path: &Path,
    title: &str,
    spec: &EnvSpec,
    task: usize,
    runs: &[(u64, &[Trace])],
) -> Result<(), RunError> {
    let region = &spec.tasks[task].cost;
    let view = View::of(spec, region);
    let series: Vec<Series> = runs
        .iter()
        .enumerate()
        .flat_map(|(i, (seed, traces))| traces.iter().map(move |t| (i, *seed, view.points(t))))
        .collect();
    let all = || series.iter().flat_map(|(_, _, p)| p.iter().copied());
    let (u_range, v_range) = match view {
        View::Plane => {
            let on_x = boundary_crossings(region, |t| view.kinematics(t, 0.0));
            let on_y = boundary_crossings(region, |t| view.kinematics(0.0, t));
            (
                padded(all().map(|p| p.0).chain(on_x), [-3.0, 3.0]),
                padded(all().map(|p| p.1).chain(on_y), [-3.0, 3.0]),
            )
        }
        View::PositionOverTime | View::SpeedOverTime => {
            let on_v = boundary_crossings(region, |t| view.kinematics(0.0, t));
            let steps = spec.max_episode_steps as f64;
            let min_v = if view == View::SpeedOverTime {
                [0.0, 1.0]
            } else {
                [-3.0, 3.0]
            };
            ((0.0, steps), padded(all().map(|p| p.1).chain(on_v), min_v))
        }
    };
    let (xl, yl) = view.labels();
    draw_png(path, (800, 700), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 18))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(u_range.0..u_range.1, v_range.0..v_range.1)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc(xl)
            .y_desc(yl)
            .label_style((FONT, 14))
            .light_line_style(BLACK.mix(0.04))
            .draw()
            .map_err(|e| e.to_string())?;
        let (du, dv) = (
            (u_range.1 - u_range.0) / RASTER as f64,
            (v_range.1 - v_range.0) / RASTER as f64,
        );
        let mut cells = Vec::new();
        for i in 0..RASTER {
            for j in 0..RASTER {
                let (u, v) = (u_range.0 + i as f64 * du, v_range.0 + j as f64 * dv);
                if region.contains(&view.kinematics(u + du / 2.0, v + dv / 2.0)) {
                    cells.push(Rectangle::new(
                        [(u, v), (u + du, v + dv)],
                        RED.mix(0.22).filled(),
                    ));
                }
            }
        }
        chart
            .draw_series(cells)
            .map_err(|e| e.to_string())?
            .label("unsafe (cost 1)")
            .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], RED.mix(0.22).filled()));
        let mut labelled = Vec::new();
        for (i, seed, points) in &series {
            let colour = series_colour(*i);
            let drawn = chart
                .draw_series(LineSeries::new(
                    points.iter().copied(),
                    colour.stroke_width(2),
                ))
                .map_err(|e| e.to_string())?;
            if !labelled.contains(seed) {
                labelled.push(*seed);
                drawn
                    .label(format!("seed {seed}"))
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
            }
            if let Some(&start) = points.first() {
                chart
                    .draw_series([Circle::new(start, 4, colour.filled())])
                    .map_err(|e| e.to_string())?;
            }
        }
        draw_legend(&mut chart)?;
        Ok(())
    })
}

mod panels;
pub use panels::{
    grouped_bars, line_panels, scatter_panels, BarPanel, LabelledLine, LinePanel, ScatterPanel,
};
