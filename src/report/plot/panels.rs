//! The studies' figures: panels of scatter points, grouped bars or lines, each with a legend
//! strip under the panels.

use super::{draw_png, padded, series_colour, FONT};
use crate::run::RunError;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;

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
