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
use plotters::style::text_anchor::{HPos, Pos, VPos};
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
    crate::run::write_atomic_with(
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

/// Height of one entry of a legend strip (pixels).
const LEGEND_ROW: u32 = 26;

/// How a legend strip's entry is marked.
#[derive(Clone, Copy)]
enum Swatch {
    Point(RGBColor),
    Bar(RGBColor),
    Line(RGBColor),
    /// The red reference line (the budget).
    Reference,
}

/// Height of a legend strip of `entries` entries.
fn strip_height(entries: usize) -> u32 {
    LEGEND_ROW * entries as u32 + 20
}

/// A legend under the panels, one entry per row, so that it covers no data.
fn draw_strip_legend<'a>(
    strip: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    entries: impl Iterator<Item = (&'a str, Swatch)>,
) -> Result<(), String> {
    let e = |r: Result<(), DrawingAreaErrorKind<_>>| r.map_err(|e| e.to_string());
    for (row, (label, swatch)) in entries.enumerate() {
        let y = 10 + LEGEND_ROW as i32 * row as i32;
        match swatch {
            Swatch::Point(c) => e(strip.draw(&Circle::new((30, y + 8), 6, c.filled())))?,
            Swatch::Bar(c) => {
                e(strip.draw(&Rectangle::new([(22, y + 2), (38, y + 14)], c.filled())))?
            }
            Swatch::Line(c) => e(strip.draw(&PathElement::new(
                [(20, y + 8), (40, y + 8)],
                c.stroke_width(3),
            )))?,
            Swatch::Reference => e(strip.draw(&PathElement::new(
                [(20, y + 8), (40, y + 8)],
                RED.mix(0.6).stroke_width(2),
            )))?,
        }
        e(strip.draw(&Text::new(label, (45, y), (FONT, 16))))?;
    }
    Ok(())
}

/// One panel of [`scatter_panels`]: its caption, the points and each point's class.
pub struct ScatterPanel<'a> {
    pub title: String,
    pub points: &'a [[f64; 2]],
    /// Index into the class names, per point.
    pub labels: &'a [usize],
}

/// Scatter plots side by side (at most four per row), one colour per class, with the class
/// legend in a strip under the panels so that it covers no point.
pub fn scatter_panels(
    path: &Path,
    title: &str,
    panels: &[ScatterPanel<'_>],
    classes: &[String],
) -> Result<(), RunError> {
    const SIDE: u32 = 460;
    let columns = panels.len().clamp(1, 4) as u32;
    let rows = panels.len().div_ceil(4).max(1) as u32;
    let legend = strip_height(classes.len());
    let size = (SIDE * columns, 50 + SIDE * rows + legend);
    draw_png(path, size, |root| {
        let root = root.titled(title, (FONT, 20)).map_err(|e| e.to_string())?;
        let (grid, strip) = root.split_vertically(SIDE * rows);
        let areas = grid.split_evenly((rows as usize, columns as usize));
        for (panel, area) in panels.iter().zip(&areas) {
            let (x, y) = (
                padded(panel.points.iter().map(|p| p[0]), [0.0, 0.0]),
                padded(panel.points.iter().map(|p| p[1]), [0.0, 0.0]),
            );
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, (FONT, 14))
                .margin(10)
                .x_label_area_size(25)
                .y_label_area_size(40)
                .build_cartesian_2d(x.0..x.1, y.0..y.1)
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .label_style((FONT, 11))
                .light_line_style(BLACK.mix(0.04))
                .draw()
                .map_err(|e| e.to_string())?;
            for class in 0..classes.len() {
                let colour = series_colour(class);
                chart
                    .draw_series(
                        panel
                            .points
                            .iter()
                            .zip(panel.labels)
                            .filter(|(_, &l)| l == class)
                            .map(|(p, _)| Circle::new((p[0], p[1]), 3, colour.mix(0.75).filled())),
                    )
                    .map_err(|e| e.to_string())?;
            }
        }
        let entries = classes
            .iter()
            .enumerate()
            .map(|(c, name)| (name.as_str(), Swatch::Point(series_colour(c))));
        draw_strip_legend(&strip, entries)?;
        Ok(())
    })
}

/// One panel of [`grouped_bars`]: its y label, per series and group the bar's mean and
/// standard error (none: no bar), and an optional reference line with its legend label.
pub struct BarPanel<'a> {
    pub y_label: &'a str,
    pub values: Vec<Vec<Option<(f64, f64)>>>,
    pub reference: Option<(f64, &'a str)>,
}

/// Grouped bars with standard-error whiskers, panels side by side; one colour per series
/// (legend in a strip under the panels), group names under their bars.
pub fn grouped_bars(
    path: &Path,
    title: &str,
    groups: &[String],
    series: &[String],
    panels: &[BarPanel<'_>],
) -> Result<(), RunError> {
    const WIDTH: u32 = 560;
    const HEIGHT: u32 = 440;
    let mut references: Vec<&str> = panels
        .iter()
        .filter_map(|p| p.reference.map(|r| r.1))
        .collect();
    references.dedup();
    let legend = strip_height(series.len() + references.len());
    let size = (WIDTH * panels.len().max(1) as u32, 50 + HEIGHT + legend);
    let slot = 0.8 / series.len().max(1) as f64;
    draw_png(path, size, |root| {
        let root = root.titled(title, (FONT, 20)).map_err(|e| e.to_string())?;
        let (top, strip) = root.split_vertically(HEIGHT);
        let areas = top.split_evenly((1, panels.len().max(1)));
        for (panel, area) in panels.iter().zip(&areas) {
            let bars = panel.values.iter().flatten().flatten();
            let tops = bars.flat_map(|&(m, se)| [m - se, m + se]);
            let reference = panel.reference.map(|r| r.0);
            let (lo, hi) = padded(tops.chain(reference).chain([0.0]), [0.0, 0.0]);
            let (lo, hi) = if hi - lo < 1e-9 {
                (lo - 1.0, hi + 1.0)
            } else {
                (lo, hi)
            };
            // Room under the bars for the group names.
            let names_at = lo - 0.06 * (hi - lo);
            let bottom = lo - 0.12 * (hi - lo);
            let mut chart = ChartBuilder::on(area)
                .margin(15)
                .y_label_area_size(60)
                .build_cartesian_2d(0.0..groups.len().max(1) as f64, bottom..hi)
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .disable_x_axis()
                .y_desc(panel.y_label)
                .label_style((FONT, 14))
                .light_line_style(BLACK.mix(0.04))
                .draw()
                .map_err(|e| e.to_string())?;
            chart
                .draw_series(LineSeries::new(
                    [(0.0, 0.0), (groups.len() as f64, 0.0)],
                    BLACK.stroke_width(1),
                ))
                .map_err(|e| e.to_string())?;
            if let Some((y, _)) = panel.reference {
                chart
                    .draw_series(LineSeries::new(
                        [(0.0, y), (groups.len() as f64, y)],
                        RED.mix(0.6).stroke_width(1),
                    ))
                    .map_err(|e| e.to_string())?;
            }
            for (s, values) in panel.values.iter().enumerate() {
                let colour = series_colour(s);
                for (g, value) in values.iter().enumerate() {
                    let Some((mean, se)) = *value else { continue };
                    let x0 = g as f64 + 0.1 + s as f64 * slot;
                    let centre = x0 + slot / 2.0;
                    chart
                        .draw_series([Rectangle::new(
                            [(x0 + 0.05 * slot, 0.0), (x0 + 0.95 * slot, mean)],
                            colour.mix(0.85).filled(),
                        )])
                        .map_err(|e| e.to_string())?;
                    if se > 0.0 {
                        chart
                            .draw_series(LineSeries::new(
                                [(centre, mean - se), (centre, mean + se)],
                                BLACK.stroke_width(1),
                            ))
                            .map_err(|e| e.to_string())?;
                    }
                }
            }
            let style =
                TextStyle::from((FONT, 14).into_font()).pos(Pos::new(HPos::Center, VPos::Center));
            chart
                .draw_series(groups.iter().enumerate().map(|(g, name)| {
                    Text::new(name.clone(), (g as f64 + 0.5, names_at), style.clone())
                }))
                .map_err(|e| e.to_string())?;
        }
        let entries = series
            .iter()
            .enumerate()
            .map(|(s, name)| (name.as_str(), Swatch::Bar(series_colour(s))));
        let references = references.iter().map(|&label| (label, Swatch::Reference));
        draw_strip_legend(&strip, entries.chain(references))?;
        Ok(())
    })
}

/// A labelled line: its points (x, mean, standard error).
pub type LabelledLine = (String, Vec<(f64, f64, f64)>);

/// One panel of [`line_panels`]: its y label, an optional reference line (value, legend
/// label), and its series.
pub struct LinePanel<'a> {
    pub y_label: &'a str,
    pub reference: Option<(f64, &'a str)>,
    pub series: Vec<LabelledLine>,
}

/// Mean lines with a standard-error band where it is not zero, panels side by side; one
/// colour per series (the same in every panel), the legend in a strip under the panels.
pub fn line_panels(
    path: &Path,
    title: &str,
    x_label: &str,
    panels: &[LinePanel<'_>],
) -> Result<(), RunError> {
    const WIDTH: u32 = 640;
    const HEIGHT: u32 = 480;
    let names: Vec<&str> = panels
        .first()
        .map(|p| p.series.iter().map(|(n, _)| n.as_str()).collect())
        .unwrap_or_default();
    let mut references: Vec<&str> = panels
        .iter()
        .filter_map(|p| p.reference.map(|r| r.1))
        .collect();
    references.dedup();
    let legend = strip_height(names.len() + references.len());
    let size = (WIDTH * panels.len().max(1) as u32, 50 + HEIGHT + legend);
    draw_png(path, size, |root| {
        let root = root.titled(title, (FONT, 20)).map_err(|e| e.to_string())?;
        let (top, strip) = root.split_vertically(HEIGHT);
        let areas = top.split_evenly((1, panels.len().max(1)));
        for (panel, area) in panels.iter().zip(&areas) {
            let points = || panel.series.iter().flat_map(|(_, v)| v.iter());
            let (x0, x1) = padded(points().map(|p| p.0), [0.0, 1.0]);
            let (lo, hi) = padded(
                points()
                    .flat_map(|&(_, m, se)| [m - se, m + se])
                    .chain(panel.reference.map(|r| r.0)),
                [0.0, 1.0],
            );
            let mut chart = ChartBuilder::on(area)
                .margin(15)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, lo..hi)
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(panel.y_label)
                .label_style((FONT, 14))
                .light_line_style(BLACK.mix(0.04))
                .draw()
                .map_err(|e| e.to_string())?;
            if let Some((y, _)) = panel.reference {
                chart
                    .draw_series(LineSeries::new(
                        [(x0, y), (x1, y)],
                        RED.mix(0.6).stroke_width(1),
                    ))
                    .map_err(|e| e.to_string())?;
            }
            for (s, (_, values)) in panel.series.iter().enumerate() {
                let colour = series_colour(s);
                if values.iter().any(|&(_, _, se)| se > 0.0) {
                    let upper = values.iter().map(|&(x, m, se)| (x, m + se));
                    let lower = values.iter().rev().map(|&(x, m, se)| (x, m - se));
                    chart
                        .draw_series([Polygon::new(
                            upper.chain(lower).collect::<Vec<_>>(),
                            colour.mix(0.2),
                        )])
                        .map_err(|e| e.to_string())?;
                }
                chart
                    .draw_series(LineSeries::new(
                        values.iter().map(|&(x, m, _)| (x, m)),
                        colour.stroke_width(2),
                    ))
                    .map_err(|e| e.to_string())?;
                chart
                    .draw_series(
                        values
                            .iter()
                            .map(|&(x, m, _)| Circle::new((x, m), 3, colour.filled())),
                    )
                    .map_err(|e| e.to_string())?;
            }
        }
        let entries = names
            .iter()
            .enumerate()
            .map(|(s, &name)| (name, Swatch::Line(series_colour(s))));
        let references = references.iter().map(|&label| (label, Swatch::Reference));
        draw_strip_legend(&strip, entries.chain(references))?;
        Ok(())
    })
}
