//! `tutelage plot`: the figures of a comparison, drawn with `plotters`, each written as SVG (for
//! the paper: vector, scales without loss) and as PNG (for slides and review systems).
//!
//! - `learning_curves`: cumulative failures against training actions, per condition: the mean
//!   over sessions with its 95% confidence band (a session that has ended keeps its total).
//! - `measures`: each Table I measure per condition, as a Tukey box (quartiles, whiskers to the
//!   furthest session within 1.5 interquartile ranges, the sessions beyond drawn as points).
//! - `feedback_q1`: per teacher, the negative and positive rewards in the first quarter of
//!   training, as the paper's Fig. 3 shows them.
//!
//! Publication sizes: a one-column figure is 3.5 in wide, a two-column one 7 in, drawn at 192
//! pixels to the inch, so that the text prints at 7.5–8.5 pt at that width; the PNG is the same
//! drawing at 1.6 times (307 dots to the inch). Colours are Okabe and Ito's palette, which people
//! with the common colour-vision deficiencies tell apart; every range is fitted to the data.
//! Figures are separated from their data ([`Curves`], [`Measures`], [`Feedback`], read with SQL
//! from the record's views), so that each is drawn the same on both backends.
//!
//! The text is DejaVu Sans, built into the binary (the `dejavu` crate): plotters lays out both
//! backends with its metrics, so a figure is the same on every machine, whatever fonts it has.

use crate::compare::FOLLOWED_THE_FLOW;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use sqlx::{Row, SqliteConnection};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error("writing {0}: {1}")]
    Io(PathBuf, std::io::Error),
    #[error("drawing {0}: {1}")]
    Draw(String, String),
    #[error("experiment {0} has no complete session")]
    Empty(String),
}

/// Okabe & Ito (2008), "Color Universal Design": blue, vermillion, bluish green, reddish
/// purple, orange, sky blue, then black.
const PALETTE: &[RGBColor] = &[
    RGBColor(0x00, 0x72, 0xB2),
    RGBColor(0xD5, 0x5E, 0x00),
    RGBColor(0x00, 0x9E, 0x73),
    RGBColor(0xCC, 0x79, 0xA7),
    RGBColor(0xE6, 0x9F, 0x00),
    RGBColor(0x56, 0xB4, 0xE9),
    RGBColor(0x00, 0x00, 0x00),
];

/// Pixels to the inch of the SVG drawing.
const PX_PER_IN: f64 = 192.0;
/// How much larger the PNG is drawn than the SVG (192 × 1.6 = 307 dots to the inch).
const PNG_SCALE: f64 = 1.6;
const FONT: &str = "sans-serif";

/// A figure's size and drawing, the same on every backend; `s` scales every length.
trait Figure {
    /// Width and height, in inches.
    fn inches(&self) -> (f64, f64);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>, s: f64)
        -> Result<(), String>;
}

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("{e:?}")
}

fn px(v: f64, s: f64) -> u32 {
    (v * s).round().max(1.0) as u32
}

/// A range from 0 (counts are never negative) to a little above `max`.
fn upto(max: f64) -> std::ops::Range<f64> {
    0.0..if max > 0.0 { max * 1.05 } else { 1.0 }
}

/// A chart of numbers against numbers.
type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A chart over `x` and `y`, each a range, its title and about how many ticks, with its axes
/// drawn (whole numbers on both: every figure here counts things).
fn axes<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    (x, x_desc, x_ticks): (std::ops::Range<f64>, &str, usize),
    (y, y_desc, y_ticks): (std::ops::Range<f64>, &str, usize),
    s: f64,
) -> Result<Chart<'a, DB>, String> {
    let mut chart = ChartBuilder::on(root)
        .margin(px(14.0, s))
        .x_label_area_size(px(64.0, s))
        .y_label_area_size(px(78.0, s))
        .build_cartesian_2d(x, y)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_labels(x_ticks)
        .y_labels(y_ticks)
        .label_style((FONT, 20.0 * s))
        .axis_desc_style((FONT, 22.0 * s))
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .draw()
        .map_err(err)?;
    Ok(chart)
}

/// The series' names, in a box at `at`.
fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    at: SeriesLabelPosition,
    s: f64,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(at)
        .margin(px(10.0, s))
        .legend_area_size(px(36.0, s))
        .label_font((FONT, 20.0 * s))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .draw()
        .map_err(err)
}

/// The measured curves: per condition, its number of sessions and the mean of cumulative
/// failures at each x with its 95% half-width.
pub struct Curves {
    pub curves: Vec<(String, usize, Vec<(f64, f64, f64)>)>,
    /// The most training actions of any session: the x axis ends there.
    pub max_actions: f64,
}

impl Figure for Curves {
    fn inches(&self) -> (f64, f64) {
        (3.5, 2.6)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        s: f64,
    ) -> Result<(), String> {
        let ymax = self
            .curves
            .iter()
            .flat_map(|(_, _, p)| p.iter().map(|(_, m, h)| m + h))
            .fold(0.0, f64::max);
        let mut chart = axes(
            root,
            (0.0..self.max_actions.max(1.0), "training actions", 6),
            (upto(ymax), "cumulative failures", 6),
            s,
        )?;
        for (i, (c, n, pts)) in self.curves.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let mut band: Vec<(f64, f64)> = pts.iter().map(|(x, m, h)| (*x, m + h)).collect();
            band.extend(pts.iter().rev().map(|(x, m, h)| (*x, (m - h).max(0.0))));
            chart
                .draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))
                .map_err(err)?;
            let width = px(3.0, s);
            chart
                .draw_series(LineSeries::new(
                    pts.iter().map(|(x, m, _)| (*x, *m)),
                    color.stroke_width(width),
                ))
                .map_err(err)?
                .label(format!("{c} (n = {n})"))
                .legend(move |(x, y)| {
                    PathElement::new(
                        vec![(x, y), (x + (28.0 * s) as i32, y)],
                        color.stroke_width(width),
                    )
                });
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft, s)
    }
}

/// One measure's values per condition, in the conditions' order.
pub struct Panel {
    pub label: String,
    pub unit: &'static str,
    pub by_condition: Vec<(String, Vec<f64>)>,
}

pub struct Measures {
    pub panels: Vec<Panel>,
}

impl Measures {
    /// Three panels a row.
    fn rows(&self) -> usize {
        self.panels.len().div_ceil(3).max(1)
    }
}

/// The `p`-quantile of sorted `v`, interpolated between its neighbours.
fn quantile(v: &[f64], p: f64) -> f64 {
    let at = (v.len() - 1) as f64 * p;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (at - lo as f64)
}

/// A Tukey box: the quartiles, the whiskers' ends (the furthest values within 1.5 IQR of the
/// box) and the values beyond them.
fn tukey(values: &[f64]) -> ([f64; 5], Vec<f64>) {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let (q1, q2, q3) = (quantile(&v, 0.25), quantile(&v, 0.5), quantile(&v, 0.75));
    let (lo, hi) = (q1 - 1.5 * (q3 - q1), q3 + 1.5 * (q3 - q1));
    let inside = |x: &&f64| **x >= lo && **x <= hi;
    let low = v.iter().find(inside).copied().unwrap_or(q1);
    let high = v.iter().rev().find(inside).copied().unwrap_or(q3);
    let beyond = v.iter().copied().filter(|x| *x < lo || *x > hi).collect();
    ([low, q1, q2, q3, high], beyond)
}

impl Figure for Measures {
    fn inches(&self) -> (f64, f64) {
        (7.0, 2.2 * self.rows() as f64)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        s: f64,
    ) -> Result<(), String> {
        let cells = root.split_evenly((self.rows(), 3));
        for (panel, area) in self.panels.iter().zip(cells.iter()) {
            let k = panel.by_condition.len().max(1) as f64;
            let (lo, hi) = panel
                .by_condition
                .iter()
                .flat_map(|(_, v)| v.iter().copied())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                    (a.min(x), b.max(x))
                });
            let pad = ((hi - lo) * 0.06).max(0.5);
            let y = (lo - pad).max(0.0)..hi + pad;
            let mut chart = ChartBuilder::on(area)
                .margin(px(10.0, s))
                .caption(&panel.label, (FONT, 22.0 * s))
                .x_label_area_size(px(40.0, s))
                .y_label_area_size(px(76.0, s))
                .build_cartesian_2d(-0.5..k - 0.5, y.clone())
                .map_err(err)?;
            chart
                .configure_mesh()
                .disable_mesh()
                .disable_x_axis()
                .y_desc(panel.unit)
                .y_labels(5)
                .label_style((FONT, 19.0 * s))
                .axis_desc_style((FONT, 20.0 * s))
                .y_label_formatter(&|v| format!("{v:.0}"))
                .draw()
                .map_err(err)?;
            let half = 0.28;
            for (i, (cond, values)) in panel.by_condition.iter().enumerate() {
                if values.is_empty() {
                    continue;
                }
                let color = PALETTE[i % PALETTE.len()];
                let x = i as f64;
                let ([low, q1, q2, q3, high], beyond) = tukey(values);
                let line = color.stroke_width(px(2.0, s));
                chart
                    .draw_series([
                        Rectangle::new([(x - half, q1), (x + half, q3)], color.mix(0.25).filled()),
                        Rectangle::new([(x - half, q1), (x + half, q3)], line),
                    ])
                    .map_err(err)?;
                let w = half / 2.0;
                chart
                    .draw_series([
                        PathElement::new(
                            vec![(x - half, q2), (x + half, q2)],
                            color.stroke_width(px(4.0, s)),
                        ),
                        PathElement::new(vec![(x, q3), (x, high)], line),
                        PathElement::new(vec![(x, q1), (x, low)], line),
                        PathElement::new(vec![(x - w, high), (x + w, high)], line),
                        PathElement::new(vec![(x - w, low), (x + w, low)], line),
                    ])
                    .map_err(err)?;
                chart
                    .draw_series(
                        beyond.iter().map(|v| {
                            Circle::new((x, *v), px(4.0, s), color.stroke_width(px(2.0, s)))
                        }),
                    )
                    .map_err(err)?;
                // The condition's name under its box (the x axis has no numbers of its own),
                // placed in the backend's coordinates, which are the root's.
                let (bx, by) = chart.backend_coord(&(x, y.start));
                root.draw(&Text::new(
                    format!("{cond} ({})", values.len()),
                    (bx, by + px(8.0, s) as i32),
                    (FONT, 19.0 * s)
                        .into_font()
                        .color(&BLACK)
                        .pos(Pos::new(HPos::Center, VPos::Top)),
                ))
                .map_err(err)?;
            }
        }
        Ok(())
    }
}

/// Per teacher of one condition: its index and its negative and positive rewards in the first
/// quarter of training.
pub struct Feedback {
    pub condition: String,
    pub teachers: Vec<(i64, i64, i64)>,
}

impl Figure for Feedback {
    fn inches(&self) -> (f64, f64) {
        (7.0, 2.8)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        s: f64,
    ) -> Result<(), String> {
        let n = self.teachers.len().max(1) as f64;
        let ymax = self
            .teachers
            .iter()
            .map(|(_, a, b)| *a.max(b))
            .max()
            .unwrap_or(1) as f64;
        let x = format!("teacher ({}; first quarter of training)", self.condition);
        let mut chart = axes(root, (0.0..n, &x, 10), (upto(ymax), "rewards", 5), s)?;
        let (neg, pos) = (PALETTE[1], PALETTE[0]);
        for (label, color, left, pick) in [
            ("negative", neg, 0.08, 1usize),
            ("positive", pos, 0.50, 2usize),
        ] {
            chart
                .draw_series(self.teachers.iter().enumerate().map(|(i, t)| {
                    let v = if pick == 1 { t.1 } else { t.2 } as f64;
                    let x = i as f64 + left;
                    Rectangle::new([(x, 0.0), (x + 0.42, v)], color.filled())
                }))
                .map_err(err)?
                .label(label)
                .legend(move |(x, y)| {
                    let h = (7.0 * s) as i32;
                    Rectangle::new([(x, y - h), (x + 2 * h, y + h)], color.filled())
                });
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight, s)
    }
}

async fn curves(db: &mut SqliteConnection, experiment: &str) -> Result<Curves, PlotError> {
    let sessions = sqlx::query(&format!("SELECT run_id, condition, actions FROM session_measures WHERE experiment = ? AND {FOLLOWED_THE_FLOW} ORDER BY condition, run_id"))
        .bind(experiment)
        .fetch_all(&mut *db)
        .await?;
    let failures = sqlx::query(&format!(
        "SELECT s.run_id, s.step FROM steps s JOIN session_measures m USING (run_id) \
         WHERE m.experiment = ? AND m.{FOLLOWED_THE_FLOW} AND s.phase = 'training' AND s.outcome = 'disaster' ORDER BY s.run_id, s.step",
    ))
    .bind(experiment)
    .fetch_all(&mut *db)
    .await?;
    let mut by_run: BTreeMap<String, Vec<i64>> = BTreeMap::new();
    for f in failures {
        by_run.entry(f.get(0)).or_default().push(f.get(1));
    }
    let mut conditions: BTreeMap<String, Vec<(String, i64)>> = BTreeMap::new();
    for s in sessions {
        conditions
            .entry(s.get(1))
            .or_default()
            .push((s.get(0), s.get(2)));
    }
    let max_actions = conditions
        .values()
        .flatten()
        .map(|(_, a)| *a)
        .max()
        .unwrap_or(1) as f64;
    let xs: Vec<f64> = (0..=100).map(|i| max_actions * i as f64 / 100.0).collect();
    let mut curves = Vec::new();
    for (c, runs) in &conditions {
        let mut pts = Vec::new();
        for &x in &xs {
            let vals: Vec<f64> = runs
                .iter()
                .map(|(r, _)| {
                    by_run
                        .get(r)
                        .map_or(0, |v| v.iter().filter(|s| (**s as f64) < x).count())
                        as f64
                })
                .collect();
            let n = vals.len() as f64;
            let m = vals.iter().sum::<f64>() / n;
            let sd = if vals.len() > 1 {
                (vals.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
            } else {
                0.0
            };
            pts.push((x, m, 1.96 * sd / n.sqrt()));
        }
        curves.push((c.clone(), runs.len(), pts));
    }
    Ok(Curves {
        curves,
        max_actions,
    })
}

/// What each measure counts, for its panel's axis.
fn unit(measure: &str) -> &'static str {
    match measure {
        "unique_states" => "states",
        "failures" | "failures_before_goal" => "failures",
        "demonstrations" => "demonstrations",
        "turns" => "turns",
        _ => "actions",
    }
}

async fn measures(db: &mut SqliteConnection, experiment: &str) -> Result<Measures, PlotError> {
    let rows = sqlx::query(&format!("SELECT condition, measure, CAST(value AS REAL) FROM measure_values WHERE experiment = ? AND {FOLLOWED_THE_FLOW} ORDER BY condition, run_id"))
        .bind(experiment)
        .fetch_all(&mut *db)
        .await?;
    let mut data: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    for r in rows {
        data.entry(r.get(1))
            .or_default()
            .entry(r.get(0))
            .or_default()
            .push(r.get(2));
    }
    let panels = crate::compare::MEASURES
        .iter()
        .filter_map(|(measure, label)| {
            data.remove(*measure).map(|by| Panel {
                label: (*label).to_owned(),
                unit: unit(measure),
                by_condition: by.into_iter().collect(),
            })
        })
        .collect();
    Ok(Measures { panels })
}

async fn feedback(db: &mut SqliteConnection, experiment: &str) -> Result<Feedback, PlotError> {
    let rows = sqlx::query(&format!(
        "SELECT teacher_index, condition, negative_q1, positive_q1 FROM session_measures WHERE experiment = ? \
         AND {FOLLOWED_THE_FLOW} AND condition = (SELECT MIN(condition) FROM session_measures WHERE experiment = ?) ORDER BY teacher_index",
    ))
    .bind(experiment)
    .bind(experiment)
    .fetch_all(&mut *db)
    .await?;
    Ok(Feedback {
        condition: rows.first().map(|r| r.get(1)).unwrap_or_default(),
        teachers: rows
            .iter()
            .map(|r| (r.get(0), r.get(2), r.get(3)))
            .collect(),
    })
}

/// The figures' one font, DejaVu Sans (built in: plotters measures text with it for the
/// layout of both backends, and draws the PNGs' with it), registered once.
fn register_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    ok.then_some(())
        .ok_or_else(|| PlotError::Draw("figures".into(), "the built-in font did not load".into()))
}

fn write_figure(dir: &Path, name: &str, f: &impl Figure) -> Result<Vec<PathBuf>, PlotError> {
    let (w, h) = f.inches();
    let size = |scale: f64| {
        (
            (w * PX_PER_IN * scale) as u32,
            (h * PX_PER_IN * scale) as u32,
        )
    };
    let drawn = |e: String| PlotError::Draw(name.to_owned(), e);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size(1.0)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| drawn(err(e)))?;
        f.draw(&root, 1.0).map_err(drawn)?;
        root.present().map_err(|e| drawn(err(e)))?;
    }
    let path = dir.join(format!("{name}.svg"));
    std::fs::write(&path, svg).map_err(|e| PlotError::Io(path.clone(), e))?;
    let (pw, ph) = size(PNG_SCALE);
    let mut rgb = vec![0u8; pw as usize * ph as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (pw, ph)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| drawn(err(e)))?;
        f.draw(&root, PNG_SCALE).map_err(drawn)?;
        root.present().map_err(|e| drawn(err(e)))?;
    }
    let png = dir.join(format!("{name}.png"));
    let encoded = png_of(pw, ph, &rgb).map_err(|e| drawn(e.to_string()))?;
    std::fs::write(&png, encoded).map_err(|e| PlotError::Io(png.clone(), e))?;
    Ok(vec![path, png])
}

/// An RGB drawing as a PNG that says its resolution (`PX_PER_IN × PNG_SCALE` dots an inch),
/// so that a journal's page takes it at the figure's size. The `png` crate directly: plotters'
/// own encoder brings the `image` crate (JPEG, BMP and more) for this one call.
fn png_of(w: u32, h: u32, rgb: &[u8]) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    let mut e = png::Encoder::new(&mut out, w, h);
    e.set_color(png::ColorType::Rgb);
    e.set_depth(png::BitDepth::Eight);
    let per_metre = (PX_PER_IN * PNG_SCALE / 0.0254).round() as u32;
    e.set_pixel_dims(Some(png::PixelDimensions {
        xppu: per_metre,
        yppu: per_metre,
        unit: png::Unit::Meter,
    }));
    e.write_header()?.write_image_data(rgb)?;
    Ok(out)
}

/// Writes the three figures of `experiment` into `dir`, each as SVG and PNG.
pub async fn plot(
    db: &mut SqliteConnection,
    experiment: &str,
    dir: &Path,
) -> Result<Vec<PathBuf>, PlotError> {
    let n: i64 = sqlx::query_scalar(&format!(
        "SELECT COUNT(*) FROM session_measures WHERE experiment = ? AND {FOLLOWED_THE_FLOW}"
    ))
    .bind(experiment)
    .fetch_one(&mut *db)
    .await?;
    if n == 0 {
        return Err(PlotError::Empty(experiment.into()));
    }
    std::fs::create_dir_all(dir).map_err(|e| PlotError::Io(dir.to_owned(), e))?;
    register_font()?;
    let mut files = write_figure(dir, "learning_curves", &curves(db, experiment).await?)?;
    files.extend(write_figure(
        dir,
        "measures",
        &measures(db, experiment).await?,
    )?);
    files.extend(write_figure(
        dir,
        "feedback_q1",
        &feedback(db, experiment).await?,
    )?);
    Ok(files)
}
#[cfg(test)]
mod tests {
    use super::*;

    fn svg(f: &impl Figure) -> String {
        register_font().unwrap();
        let (w, h) = f.inches();
        let mut out = String::new();
        {
            let size = ((w * PX_PER_IN) as u32, (h * PX_PER_IN) as u32);
            let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
            f.draw(&root, 1.0).unwrap();
            root.present().unwrap();
        }
        out
    }

    /// The texts of an SVG, in order.
    fn texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|t| {
                Some(
                    t.split_once('>')?
                        .1
                        .split_once("</text>")?
                        .0
                        .trim()
                        .to_owned(),
                )
            })
            .collect()
    }

    #[test]
    fn a_learning_curve_ends_where_the_data_end_and_names_its_axes() {
        let pts = |k: f64| {
            (0..=10)
                .map(|i| (73.0 * i as f64, k * i as f64, 0.5))
                .collect()
        };
        let f = Curves {
            curves: vec![
                ("baseline".into(), 97, pts(0.7)),
                ("undo".into(), 97, pts(0.4)),
            ],
            max_actions: 730.0,
        };
        let t = texts(&svg(&f));
        for label in [
            "training actions",
            "cumulative failures",
            "baseline (n = 97)",
            "undo (n = 97)",
        ] {
            assert!(t.iter().any(|x| x == label), "{label} missing from {t:?}");
        }
        // The ticks stay within the data: nothing past 730 actions, nothing far past 7.5 failures.
        let numbers: Vec<f64> = t.iter().filter_map(|x| x.parse().ok()).collect();
        assert!(numbers.iter().any(|n| *n >= 600.0), "{numbers:?}");
        assert!(numbers.iter().all(|n| *n <= 730.0), "{numbers:?}");
        // Tick labels and axis titles are separate texts (no "failures5.0").
        assert!(
            t.iter().all(|x| x.parse::<f64>().is_ok()
                || !x.chars().any(|c| c.is_ascii_digit())
                || x.contains('(')),
            "{t:?}"
        );
    }

    #[test]
    fn each_measure_panel_has_its_unit_and_each_box_its_condition() {
        let f = Measures {
            panels: vec![Panel {
                label: "# F".into(),
                unit: "failures",
                by_condition: vec![
                    ("baseline".into(), vec![3.0, 5.0, 9.0]),
                    ("undo".into(), vec![1.0, 2.0, 4.0]),
                ],
            }],
        };
        let t = texts(&svg(&f));
        for label in ["# F", "failures", "baseline (3)", "undo (3)"] {
            assert!(t.iter().any(|x| x == label), "{label} missing from {t:?}");
        }
        let f = Feedback {
            condition: "baseline".into(),
            teachers: vec![(0, 3, 9), (1, 5, 2)],
        };
        let t = texts(&svg(&f));
        for label in ["rewards", "negative", "positive"] {
            assert!(t.iter().any(|x| x == label), "{label} missing from {t:?}");
        }
    }

    #[test]
    fn a_tukey_box_ends_its_whiskers_at_sessions_and_shows_the_rest_as_points() {
        let (b, beyond) = tukey(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 40.0]);
        assert_eq!(b, [1.0, 3.0, 5.0, 7.0, 8.0]);
        assert_eq!(beyond, [40.0]);
        let (b, beyond) = tukey(&[5.0]);
        assert_eq!((b, beyond.len()), ([5.0; 5], 0));
    }
}
