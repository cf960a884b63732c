//! Line charts as PNG (plotters, bitmap backend): a figure is a grid of panels, a panel a set of
//! labelled series. Knows nothing about the paper; `reproduce` decides what to draw.
//!
//! Text is rendered with plotters' `ab_glyph` backend from the bundled DejaVu Sans
//! (`assets/fonts/`), so drawing needs no system font libraries (fontconfig, freetype).

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

/// DejaVu Sans (license in `assets/fonts/LICENSE-DejaVu`).
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers [`FONT`] as plotters' `sans-serif` family, once per process.
fn register_font() -> Result<(), String> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err("the bundled font assets/fonts/DejaVuSans.ttf could not be loaded".into())
    }
}

/// Colour-blind-safe palette (Okabe–Ito), in the order series usually need.
pub const PALETTE: [RGBColor; 7] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(0, 0, 0),
];

#[derive(Debug, Clone)]
pub struct Series {
    /// Empty: not in the legend (e.g. the second of a ±3σ pair).
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    pub dashed: bool,
    pub width: u32,
    /// Mark the first point with a dot (trajectory starts).
    pub mark_start: bool,
}

impl Series {
    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>, color: RGBColor) -> Self {
        Self {
            label: label.into(),
            points,
            color,
            dashed: false,
            width: 2,
            mark_start: false,
        }
    }
    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
    pub fn width(mut self, w: u32) -> Self {
        self.width = w;
        self
    }
    pub fn mark_start(mut self) -> Self {
        self.mark_start = true;
        self
    }
}

#[derive(Debug, Clone, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Same scale on both axes (phase portraits).
    pub equal_aspect: bool,
    /// Fixed y range instead of the data's.
    pub y_range: Option<(f64, f64)>,
}

fn data_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 * hi.abs().max(1e-300) || hi == lo {
        let pad = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        return (lo - pad, hi + pad);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// The corner whose quarter-sized box covers the fewest data points, so the legend hides little.
///
/// `frac` is the legend's size as a fraction of the plotting area (width, height).
fn legend_corner(
    p: &Panel,
    xr: (f64, f64),
    yr: (f64, f64),
    frac: (f64, f64),
) -> SeriesLabelPosition {
    let (wx, wy) = ((xr.1 - xr.0) * frac.0, (yr.1 - yr.0) * frac.1);
    let corners = [
        (SeriesLabelPosition::UpperRight, xr.1 - wx, yr.1 - wy),
        (SeriesLabelPosition::LowerRight, xr.1 - wx, yr.0),
        (SeriesLabelPosition::UpperLeft, xr.0, yr.1 - wy),
        (SeriesLabelPosition::LowerLeft, xr.0, yr.0),
    ];
    let count = |x0: f64, y0: f64| {
        p.series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|q| q.0 >= x0 && q.0 <= x0 + wx && q.1 >= y0 && q.1 <= y0 + wy)
            .count()
    };
    let mut best = (usize::MAX, SeriesLabelPosition::UpperRight);
    for (pos, x0, y0) in corners {
        let c = count(x0, y0);
        // Strictly fewer: ties keep the earlier (conventional upper-right) corner.
        if c < best.0 {
            best = (c, pos);
        }
    }
    best.1
}

/// Draws `panels` in a `rows × cols` grid into a PNG of `size` pixels.
pub fn draw(
    path: &Path,
    size: (u32, u32),
    grid: (usize, usize),
    panels: &[Panel],
) -> Result<(), String> {
    register_font()?;
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let areas = root.split_evenly(grid);
    for (panel, area) in panels.iter().zip(areas.iter()) {
        draw_panel(panel, area).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

fn draw_panel(
    p: &Panel,
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
) -> Result<(), Box<dyn std::error::Error>> {
    let pts = || p.series.iter().flat_map(|s| s.points.iter());
    let mut xr = data_range(pts().map(|q| q.0));
    let mut yr = p.y_range.unwrap_or_else(|| data_range(pts().map(|q| q.1)));
    let (w, h) = area.dim_in_pixel();
    let (label_x, label_y, margin) = (48u32, 80u32, 18u32);
    if p.equal_aspect {
        let pw = f64::from(w.saturating_sub(label_y + 2 * margin).max(1));
        let ph = f64::from(h.saturating_sub(label_x + 2 * margin + 30).max(1));
        let per_px = ((xr.1 - xr.0) / pw).max((yr.1 - yr.0) / ph);
        let (cx, cy) = ((xr.0 + xr.1) / 2.0, (yr.0 + yr.1) / 2.0);
        xr = (cx - per_px * pw / 2.0, cx + per_px * pw / 2.0);
        yr = (cy - per_px * ph / 2.0, cy + per_px * ph / 2.0);
    }
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 22))
        .margin(margin)
        .x_label_area_size(label_x)
        .y_label_area_size(label_y)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 17))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    for s in &p.series {
        let style = ShapeStyle::from(&s.color).stroke_width(s.width);
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|q| q.0.is_finite() && q.1.is_finite())
            .collect();
        let anno = if s.dashed {
            chart.draw_series(DashedLineSeries::new(pts.clone(), 9, 6, style))?
        } else {
            chart.draw_series(LineSeries::new(pts.clone(), style))?
        };
        if !s.label.is_empty() {
            // Two segments either way, so both styles are one element type: a gap makes it dashed.
            let (a, b) = if s.dashed {
                ((0, 9), (15, 24))
            } else {
                ((0, 12), (12, 24))
            };
            let (color, width) = (s.color, s.width);
            anno.label(s.label.clone()).legend(move |(x, y)| {
                let style = ShapeStyle::from(&color).stroke_width(width);
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(a.0, 0), (a.1, 0)], style)
                    + PathElement::new(vec![(b.0, 0), (b.1, 0)], style)
            });
        }
        if let (true, Some(&first)) = (s.mark_start, pts.first()) {
            chart.draw_series(std::iter::once(Circle::new(first, 4, s.color.filled())))?;
        }
    }
    let entries = p.series.iter().filter(|s| !s.label.is_empty()).count();
    let (pw, ph) = chart.plotting_area().dim_in_pixel();
    let longest = p
        .series
        .iter()
        .map(|s| s.label.chars().count())
        .max()
        .unwrap_or(0);
    // Legend box in pixels: swatch + text at ~8 px per character, ~20 px per entry; plus margin.
    let legend_frac = (
        ((60 + 8 * longest) as f64 / f64::from(pw.max(1))).min(1.0),
        ((20 * entries + 30) as f64 / f64::from(ph.max(1))).min(1.0),
    );
    if entries > 0 {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .label_font(("sans-serif", 15))
            .position(legend_corner(p, xr, yr, legend_frac))
            .draw()?;
    }
    Ok(())
}
