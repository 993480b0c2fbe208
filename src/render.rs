//! PNG pictures for operators: the colour raster of a per-field metric over the grid (change N,
//! the paper's suggested presentation; or a signed metric such as the offset or a tilt) and
//! trend plots of field values over acquisition time.
//!
//! In: a [`Grid`] with a [`Comparison`] (or per-field [`FieldValue`]s), or [`PlotSeries`].
//! Out: PNG bytes (8-bit RGB), ready to write to a file or attach to an e-mail.
//!
//! ## The raster
//! Fields are drawn in the structure frame: u to the right, v up, one metre the same number of
//! pixels on both axes, so a 100 m × 20 m wall is a wide picture. Usable fields get the colour of
//! their value on a sequential map (viridis) or, for signed metrics, a diverging blue–white–red
//! map centred on zero. Fields without a usable value (no data, rejected, error, or a value that
//! is not finite) are neutral grey with a hatch pattern per reason, listed in the legend with their
//! counts. Fields flagged significant are outlined: each cell with a black-and-white frame where
//! cells are 24 px or more, otherwise one black line around each connected group (no outline
//! below 3 px, where it would hide the colour). Named rectangles are outlined in orange and
//! labelled with their value over the grid (drawn as cells only when there is no grid). Cell ids
//! and values are written into cells large enough to hold them. The colour range runs from zero
//! (sequential) or is symmetric about zero (diverging), widened to a round tick, unless
//! [`RasterStyle::range`] fixes it.
//!
//! Every mark (hatch, label, outline) keeps clear of the cell's centre pixel, so the centre of a
//! cell larger than a few pixels always shows its fill colour; [`raster_layout`] gives the pixel
//! position of any frame point, for tests and for image maps.
//!
//! ## Fonts
//! plotters draws text through `ab_glyph` from a font registered at run time; the font is
//! DejaVu Sans from the `dejavu` crate, embedded in the binary, so no system fonts are needed.
//! [`register_fonts`] does it once per process; every drawing function calls it.

use std::collections::HashMap;
use std::sync::OnceLock;

use chrono::{DateTime, Datelike, Duration, TimeZone, Utc};
use plotters::coord::combinators::BindKeyPoints;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::prelude::*;
use plotters::style::FontStyle;
use plotters::style::colors::colormaps::{ColorMap, DerivedColorMap, ViridisRGB};
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::cluster::{Comparison, FieldComparison, FieldStatus, Grid, Rect};

/// Font family name under which the embedded font is registered (plotters' default family).
const FONT: &str = "sans-serif";

/// Registers the embedded DejaVu Sans (normal and bold) with plotters. Idempotent and
/// thread-safe: the first call registers, later calls return the first call's result.
pub fn register_fonts() -> anyhow::Result<()> {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    let r = DONE.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular())
            .map_err(|_| "DejaVu Sans regular is not a usable font".to_string())?;
        plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold())
            .map_err(|_| "DejaVu Sans bold is not a usable font".to_string())?;
        Ok(())
    });
    r.clone()
        .map_err(|e| anyhow::anyhow!("registering the plot font: {e}"))
}

// ---------------------------------------------------------------------------------------------
// Colours

/// An 8-bit RGB colour.
pub type Rgb = [u8; 3];

/// Neutral grey of fields without a usable value (equal channels: no hue, so it cannot be read
/// as a value on either colour map).
pub const NO_VALUE_GREY: Rgb = [168, 168, 168];
/// Darker grey of the hatch lines over [`NO_VALUE_GREY`].
const HATCH_GREY: Rgb = [96, 96, 96];
const WHITE: Rgb = [255, 255, 255];
const BLACKISH: Rgb = [20, 20, 20];
const AXIS: Rgb = [60, 60, 60];
/// Outline of named rectangles: a dark orange that is on neither colour map.
const NAMED_OUTLINE: Rgb = [230, 97, 1];

/// How values map to colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scale {
    /// Magnitudes (change N): viridis, from the lower to the upper end of the range.
    Sequential,
    /// Signed values (offset, tilt): blue (negative) – white (zero) – red (positive), the range
    /// symmetric about zero.
    Diverging,
}

/// Anchor colours of the diverging map, evenly spaced from −1 to +1.
const DIVERGING: [RGBColor; 7] = [
    RGBColor(33, 102, 172),
    RGBColor(103, 169, 207),
    RGBColor(209, 229, 240),
    RGBColor(247, 247, 247),
    RGBColor(253, 219, 199),
    RGBColor(239, 138, 98),
    RGBColor(178, 24, 43),
];

/// Colour at position `t` ∈ [0, 1] along the map (clamped; a non-finite `t` gives the middle).
pub fn colour_at(scale: Scale, t: f64) -> Rgb {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.5
    } as f32;
    let c = match scale {
        Scale::Sequential => ViridisRGB.get_color(t),
        Scale::Diverging => DerivedColorMap::new(&DIVERGING).get_color(t),
    };
    [c.0, c.1, c.2]
}

/// Relative luminance (0 dark … 1 light), to choose black or white text over a fill.
fn luminance(c: Rgb) -> f64 {
    (0.2126 * c[0] as f64 + 0.7152 * c[1] as f64 + 0.0722 * c[2] as f64) / 255.0
}

fn rgb(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

// ---------------------------------------------------------------------------------------------
// Numbers and ticks

/// A step of 1, 2 or 5 × 10ⁿ giving at most about `max_ticks` ticks over `range`.
fn nice_step(range: f64, max_ticks: usize) -> f64 {
    let raw = range / max_ticks.max(1) as f64;
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nf = if f <= 1.0 {
        1.0
    } else if f <= 2.0 {
        2.0
    } else if f <= 5.0 {
        5.0
    } else {
        10.0
    };
    nf * mag
}

/// Tick values (multiples of the step) within [lo, hi], and the step.
fn ticks(lo: f64, hi: f64, max_ticks: usize) -> (Vec<f64>, f64) {
    let step = nice_step(hi - lo, max_ticks);
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return (if lo.is_finite() { vec![lo] } else { vec![] }, step);
    }
    let first = (lo / step - 1e-9).ceil();
    let mut out = Vec::new();
    // A nice step gives at most about 2.5 × max_ticks ticks; the bound only guards the loop.
    for k in 0..(max_ticks * 3 + 3) {
        let t = (first + k as f64) * step;
        if t > hi + step * 1e-9 {
            break;
        }
        out.push(t);
    }
    (out, step)
}

/// Decimals that show a step of this size exactly.
fn decimals(step: f64) -> usize {
    if !(step.is_finite() && step > 0.0) || step >= 1.0 {
        0
    } else {
        ((-step.log10()) - 1e-9).ceil().clamp(0.0, 9.0) as usize
    }
}

/// A number with `d` decimals, without a "-0".
fn fmt_num(v: f64, d: usize) -> String {
    let s = format!("{v:.d$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_string()
    } else {
        s
    }
}

/// Decimals that give three significant digits to numbers of the size of `magnitude`.
fn sig_decimals(magnitude: f64) -> usize {
    let m = magnitude.abs();
    if !(m.is_finite() && m > 0.0) {
        return 0;
    }
    (2.0 - m.log10().floor()).clamp(0.0, 9.0) as usize
}

// ---------------------------------------------------------------------------------------------
// Text

/// A text style in the embedded font.
fn font(size: u32, bold: bool) -> FontDesc<'static> {
    let style = if bold {
        FontStyle::Bold
    } else {
        FontStyle::Normal
    };
    FontDesc::new(FontFamily::Name(FONT), size as f64, style)
}

/// Width of `s` in pixels at the given size (0 when the font cannot measure it).
fn text_width(s: &str, size: u32, bold: bool) -> i32 {
    font(size, bold)
        .box_size(s)
        .map(|(w, _)| w as i32)
        .unwrap_or(0)
}

/// `s` shortened with an ellipsis to fit `max_w` pixels.
fn fit_text(s: &str, size: u32, bold: bool, max_w: i32) -> String {
    if text_width(s, size, bold) <= max_w {
        return s.to_string();
    }
    let chars: Vec<char> = s.chars().collect();
    let mut n = chars.len();
    while n > 0 {
        n -= 1;
        let t: String = chars[..n].iter().collect::<String>() + "…";
        if text_width(&t, size, bold) <= max_w {
            return t;
        }
    }
    String::new()
}

/// Size (px), bold, colour and anchor of a label.
#[derive(Clone, Copy)]
struct Txt(u32, bool, Rgb, Align);

/// Horizontal anchor of a label.
#[derive(Clone, Copy)]
enum Align {
    Left,
    Centre,
    Right,
}

/// Draws `s` with its capital letters vertically centred on `y`. plotters' ab_glyph backend puts
/// the baseline half a font size below the anchor; DejaVu's capitals are 0.626 of the font size
/// tall (cap height 0.729 em over ascent + descent 1.164 em), so their centre is 0.187 of the
/// size below the anchor, which the anchor is moved up by.
fn draw_label<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    s: &str,
    x: i32,
    y: i32,
    Txt(size, bold, colour, align): Txt,
) -> anyhow::Result<()> {
    let h = match align {
        Align::Left => HPos::Left,
        Align::Centre => HPos::Center,
        Align::Right => HPos::Right,
    };
    let c = rgb(colour);
    let style = font(size, bold).color(&c).pos(Pos::new(h, VPos::Top));
    let dy = (0.187 * size as f64).round() as i32;
    area.draw_text(s, &style, (x, y - dy))
        .map_err(|e| anyhow::anyhow!("drawing the text {s:?}: {e}"))
}

// ---------------------------------------------------------------------------------------------
// Pixel canvas for the shapes of the raster (exact, fast, independent of plotters' rounding)

struct Canvas {
    w: i32,
    h: i32,
    buf: Vec<u8>,
}

impl Canvas {
    fn new(w: u32, h: u32) -> Self {
        Self {
            w: w as i32,
            h: h as i32,
            buf: vec![255; w as usize * h as usize * 3],
        }
    }

    #[inline]
    fn put(&mut self, x: i32, y: i32, c: Rgb) {
        if x >= 0 && y >= 0 && x < self.w && y < self.h {
            let i = (y as usize * self.w as usize + x as usize) * 3;
            self.buf[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Fills [x0, x1) × [y0, y1), clipped to the canvas.
    fn fill(&mut self, x0: i32, y0: i32, x1: i32, y1: i32, c: Rgb) {
        let (x0, x1) = (x0.clamp(0, self.w), x1.clamp(0, self.w));
        let (y0, y1) = (y0.clamp(0, self.h), y1.clamp(0, self.h));
        if x0 >= x1 {
            return;
        }
        for y in y0..y1 {
            let row = y as usize * self.w as usize;
            for px in self.buf[(row + x0 as usize) * 3..(row + x1 as usize) * 3].chunks_exact_mut(3)
            {
                px.copy_from_slice(&c);
            }
        }
    }

    /// A frame of width `t` just inside [x0, x1) × [y0, y1).
    fn frame(&mut self, x0: i32, y0: i32, x1: i32, y1: i32, t: i32, c: Rgb) {
        let t = t.max(1);
        self.fill(x0, y0, x1, (y0 + t).min(y1), c);
        self.fill(x0, (y1 - t).max(y0), x1, y1, c);
        self.fill(x0, y0, (x0 + t).min(x1), y1, c);
        self.fill((x1 - t).max(x0), y0, x1, y1, c);
    }

    /// Hatch lines over [x0, x1) × [y0, y1) with the pattern's phase chosen so that the lines
    /// pass half a spacing away from (cx, cy): the centre pixel keeps the fill colour.
    fn hatch(&mut self, r: [i32; 4], centre: (i32, i32), pattern: Hatch, c: Rgb) {
        const SP: i64 = 7; // spacing, px: dense enough to read as a texture, wide enough to see
        let (cx, cy) = (centre.0 as i64, centre.1 as i64);
        let on = |d: i64| (d - SP / 2).rem_euclid(SP) == 0;
        let (x0, x1) = (r[0].clamp(0, self.w), r[2].clamp(0, self.w));
        let (y0, y1) = (r[1].clamp(0, self.h), r[3].clamp(0, self.h));
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = (x as i64 - cx, y as i64 - cy);
                let hit = match pattern {
                    Hatch::Rising => on(dx + dy),
                    Hatch::Falling => on(dx - dy),
                    Hatch::Cross => on(dx + dy) || on(dx - dy),
                    Hatch::Horizontal => on(dy),
                };
                if hit {
                    self.put(x, y, c);
                }
            }
        }
    }

    /// PNG bytes of the canvas.
    fn png(&self) -> anyhow::Result<Vec<u8>> {
        encode_png(&self.buf, self.w as u32, self.h as u32)
    }
}

/// Encodes an 8-bit RGB buffer as PNG.
fn encode_png(buf: &[u8], w: u32, h: u32) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc
            .write_header()
            .map_err(|e| anyhow::anyhow!("encoding the PNG header: {e}"))?;
        wr.write_image_data(buf)
            .map_err(|e| anyhow::anyhow!("encoding the PNG image data: {e}"))?;
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Field values

/// What a field without a usable value lacks; each has its own hatch and legend entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
enum Missing {
    NoData,
    Rejected,
    Error,
    NotFinite,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Hatch {
    Rising,
    Falling,
    Cross,
    Horizontal,
}

impl Missing {
    fn of(status: FieldStatus) -> Option<Missing> {
        match status {
            FieldStatus::Ok | FieldStatus::HighRms => None,
            FieldStatus::Rejected => Some(Missing::Rejected),
            FieldStatus::NoData => Some(Missing::NoData),
            FieldStatus::Error => Some(Missing::Error),
        }
    }

    fn hatch(self) -> Hatch {
        match self {
            Missing::NoData => Hatch::Rising,
            Missing::Rejected => Hatch::Falling,
            Missing::Error => Hatch::Cross,
            Missing::NotFinite => Hatch::Horizontal,
        }
    }

    /// Legend text.
    fn label(self) -> &'static str {
        match self {
            Missing::NoData => "no data",
            Missing::Rejected => "rejected",
            Missing::Error => "error (plausibility)",
            Missing::NotFinite => "no value",
        }
    }

    /// Short text in a cell.
    fn short(self) -> &'static str {
        match self {
            Missing::NoData => "no data",
            Missing::Rejected => "rejected",
            Missing::Error => "error",
            Missing::NotFinite => "no value",
        }
    }
}

/// One field's value for [`metric_raster`], in the unit of the picture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldValue {
    /// The value (NaN or infinite: drawn as "no value").
    pub value: f64,
    /// The comparison status; fields that are not usable are drawn grey whatever the value.
    pub status: FieldStatus,
    /// Outline the field as a significant change.
    pub significant: bool,
}

impl FieldValue {
    /// Why the field has no colour, or None when it has one.
    fn missing(&self) -> Option<Missing> {
        Missing::of(self.status).or(if self.value.is_finite() {
            None
        } else {
            Some(Missing::NotFinite)
        })
    }
}

/// A per-field quantity of a [`Comparison`] that can be drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Change N, shown in mm (sequential).
    ChangeN,
    /// Offset along the reference normal, mm, positive outward (diverging).
    Offset,
    /// Tilt about u, gon (diverging).
    TiltU,
    /// Tilt about v, gon (diverging).
    TiltV,
}

impl Metric {
    /// The value in the metric's display unit.
    pub fn value(self, f: &FieldComparison) -> f64 {
        match self {
            Metric::ChangeN => f.change_n_m * 1000.0,
            Metric::Offset => f.offset_m * 1000.0,
            Metric::TiltU => f.tilt_u_gon,
            Metric::TiltV => f.tilt_v_gon,
        }
    }

    /// Name of the quantity (legend).
    pub fn quantity(self) -> &'static str {
        match self {
            Metric::ChangeN => "change N",
            Metric::Offset => "offset (+ outward)",
            Metric::TiltU => "tilt about u",
            Metric::TiltV => "tilt about v",
        }
    }

    /// Display unit.
    pub fn unit(self) -> &'static str {
        match self {
            Metric::ChangeN | Metric::Offset => "mm",
            Metric::TiltU | Metric::TiltV => "gon",
        }
    }

    /// Colour scale.
    pub fn scale(self) -> Scale {
        match self {
            Metric::ChangeN => Scale::Sequential,
            _ => Scale::Diverging,
        }
    }
}

/// How a raster is labelled and scaled.
#[derive(Debug, Clone, PartialEq)]
pub struct RasterStyle {
    /// Title line at the top.
    pub title: String,
    /// Name of the quantity, e.g. "change N" (colour-bar label).
    pub quantity: String,
    /// Unit of the values, e.g. "mm" (colour-bar label, cell values).
    pub unit: String,
    /// Colour map.
    pub scale: Scale,
    /// Fixed colour range [low, high] in the values' unit (values outside take the end colours),
    /// e.g. to compare pictures of several epochs; None: from the data (sequential: from zero,
    /// or the minimum if negative, to the maximum; diverging: ± the largest magnitude), widened to
    /// a round tick.
    pub range: Option<[f64; 2]>,
}

/// Draws one metric of a comparison over the grid; PNG bytes.
pub fn comparison_raster(
    grid: &Grid,
    comparison: &Comparison,
    metric: Metric,
    title: &str,
) -> anyhow::Result<Vec<u8>> {
    // Comparisons are in grid order; match by id when they are not (or lack fields).
    let in_order = comparison.fields.len() == grid.fields.len()
        && comparison
            .fields
            .iter()
            .zip(&grid.fields)
            .all(|(c, g)| c.id == g.id);
    let by_id: HashMap<&str, &FieldComparison> = if in_order {
        HashMap::new()
    } else {
        comparison
            .fields
            .iter()
            .map(|f| (f.id.as_str(), f))
            .collect()
    };
    let values: Vec<FieldValue> = grid
        .fields
        .iter()
        .enumerate()
        .map(|(i, g)| {
            let c = if in_order {
                comparison.fields.get(i)
            } else {
                by_id.get(g.id.as_str()).copied()
            };
            match c {
                Some(c) => FieldValue {
                    value: metric.value(c),
                    status: c.status,
                    significant: c.significant,
                },
                None => FieldValue {
                    value: f64::NAN,
                    status: FieldStatus::NoData,
                    significant: false,
                },
            }
        })
        .collect();
    let style = RasterStyle {
        title: title.to_string(),
        quantity: metric.quantity().to_string(),
        unit: metric.unit().to_string(),
        scale: metric.scale(),
        range: None,
    };
    metric_raster(grid, &values, &style)
}

/// Draws change N of every field over the grid as a colour raster with a legend; PNG bytes.
pub fn change_n_raster(
    grid: &Grid,
    comparison: &Comparison,
    title: &str,
) -> anyhow::Result<Vec<u8>> {
    comparison_raster(grid, comparison, Metric::ChangeN, title)
}

// ---------------------------------------------------------------------------------------------
// Raster layout

const MARGIN: i32 = 16;
const TITLE_SIZE: u32 = 24;
const TITLE_H: i32 = 40;
const AXIS_LABEL_SIZE: u32 = 18;
const TICK_SIZE: u32 = 16;
/// Row above the plot holding "v [m]".
const VLABEL_H: i32 = 28;
/// Column left of the plot for the v tick labels.
const YTICK_W: i32 = 64;
/// Room right of the plot for half of the last u tick label.
const RIGHT_PAD: i32 = 32;
/// Band under the plot: ticks, their labels and "u [m]".
const XAXIS_H: i32 = 62;
/// Largest plot area, px: about the width of an e-mail body on a desktop.
const PLOT_W_MAX: f64 = 1150.0;
const PLOT_H_MAX: f64 = 760.0;
/// Narrowest picture: the legend needs this much.
const MIN_W: i32 = 820;
const CELL_TEXT: u32 = 14;
const CELL_TEXT_LARGE: u32 = 16;
const LEGEND_SIZE: u32 = 16;
const LEGEND_ROW: i32 = 30;
const BAR_H: i32 = 22;

/// Where the raster's plot lies in the picture and how frame metres map to pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RasterLayout {
    /// Picture width, px (the height also depends on the legend).
    pub width: u32,
    /// Plot area [x0, y0, x1, y1], px, end exclusive: the frame extent `extent` exactly.
    pub plot: [i32; 4],
    /// The part of the frame shown, metres: the union of the drawn rectangles.
    pub extent: Rect,
    /// Pixels per metre, the same along u and v.
    pub px_per_m: f64,
}

impl RasterLayout {
    /// Pixel position (x right, y down; fractional) of frame point (u, v), metres.
    pub fn pixel(&self, u: f64, v: f64) -> (f64, f64) {
        (
            self.plot[0] as f64 + (u - self.extent.u0) * self.px_per_m,
            self.plot[3] as f64 - (v - self.extent.v0) * self.px_per_m,
        )
    }

    /// The pixel span [x0, y0, x1, y1) of a rectangle: edges rounded to the nearest pixel
    /// boundary, so neighbouring cells tile without gaps, and at least one pixel each way.
    fn span(&self, r: &Rect) -> [i32; 4] {
        let (a, b) = self.pixel(r.u0, r.v1);
        let (c, d) = self.pixel(r.u1, r.v0);
        let [px0, py0, px1, py1] = self.plot;
        let x0 = (a.round() as i32).clamp(px0, px1 - 1);
        let y0 = (b.round() as i32).clamp(py0, py1 - 1);
        let x1 = (c.round() as i32).clamp(x0 + 1, px1);
        let y1 = (d.round() as i32).clamp(y0 + 1, py1);
        [x0, y0, x1, y1]
    }
}

fn finite_rect(r: &Rect) -> bool {
    r.u0.is_finite() && r.u1.is_finite() && r.v0.is_finite() && r.v1.is_finite()
}

/// Indices of the fields drawn as cells, and of those outlined as named rectangles.
fn drawn_fields(grid: &Grid) -> (Vec<usize>, Vec<usize>) {
    let n_cells = grid.n_cells.min(grid.fields.len());
    let ok = |i: &usize| {
        let r = &grid.fields[*i].rect;
        finite_rect(r) && r.u1 >= r.u0 && r.v1 >= r.v0
    };
    let cells: Vec<usize> = (0..n_cells).filter(ok).collect();
    let named: Vec<usize> = (n_cells..grid.fields.len()).filter(ok).collect();
    if cells.is_empty() {
        // No grid: the named rectangles are the fields, drawn filled.
        (named, Vec::new())
    } else {
        (cells, named)
    }
}

/// The pixel geometry of the raster of `grid` (the same for every metric).
pub fn raster_layout(grid: &Grid) -> RasterLayout {
    let (cells, named) = drawn_fields(grid);
    let mut e = Rect {
        u0: f64::INFINITY,
        v0: f64::INFINITY,
        u1: f64::NEG_INFINITY,
        v1: f64::NEG_INFINITY,
    };
    for &i in cells.iter().chain(&named) {
        let r = &grid.fields[i].rect;
        e.u0 = e.u0.min(r.u0);
        e.v0 = e.v0.min(r.v0);
        e.u1 = e.u1.max(r.u1);
        e.v1 = e.v1.max(r.v1);
    }
    if !(e.u0.is_finite() && e.u1.is_finite()) {
        e = Rect {
            u0: 0.0,
            v0: 0.0,
            u1: 1.0,
            v1: 1.0,
        };
    }
    // A zero-width extent (one degenerate field) still needs a scale: give it the other side's
    // size, or a metre.
    let (mut du, mut dv) = (e.u1 - e.u0, e.v1 - e.v0);
    if du.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        du = if dv > 0.0 { dv } else { 1.0 };
        e.u1 = e.u0 + du;
    }
    if dv.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        dv = du;
        e.v1 = e.v0 + dv;
    }
    let s = (PLOT_W_MAX / du).min(PLOT_H_MAX / dv);
    let plot_w = ((du * s).round() as i32).clamp(1, PLOT_W_MAX as i32);
    let plot_h = ((dv * s).round() as i32).clamp(1, PLOT_H_MAX as i32);
    // The scale the rounded plot really has (the larger side is exact; for the other the
    // rounding is at most half a pixel).
    let s = if du * s >= dv * s {
        plot_w as f64 / du
    } else {
        plot_h as f64 / dv
    };
    let width = (2 * MARGIN + YTICK_W + plot_w + RIGHT_PAD).max(MIN_W);
    let avail = width - 2 * MARGIN - YTICK_W - RIGHT_PAD;
    let x0 = MARGIN + YTICK_W + (avail - plot_w) / 2;
    let y0 = MARGIN + TITLE_H + VLABEL_H;
    RasterLayout {
        width: width as u32,
        plot: [x0, y0, x0 + plot_w, y0 + plot_h],
        extent: e,
        px_per_m: s,
    }
}

/// One legend entry under the colour bar.
enum Entry {
    Missing(Missing, usize),
    Significant(usize),
    Named,
    Text(String),
}

impl Entry {
    fn text(&self) -> String {
        match self {
            Entry::Missing(m, n) => format!("{} ({n})", m.label()),
            Entry::Significant(n) => format!("significant change, χ² 95 % ({n})"),
            Entry::Named => "named field".to_string(),
            Entry::Text(s) => s.clone(),
        }
    }
}

const SWATCH_W: i32 = 30;
const SWATCH_H: i32 = 20;

/// Lays the legend entries out in rows of at most `max_w` px: (row, x offset) per entry.
fn flow(entries: &[Entry], max_w: i32) -> (Vec<(i32, i32)>, i32) {
    let mut pos = Vec::with_capacity(entries.len());
    let (mut row, mut x) = (0, 0);
    for e in entries {
        let sw = if matches!(e, Entry::Text(_)) {
            0
        } else {
            SWATCH_W + 8
        };
        let w = sw + text_width(&e.text(), LEGEND_SIZE, false) + 28;
        if x > 0 && x + w > max_w {
            row += 1;
            x = 0;
        }
        pos.push((row, x));
        x += w;
    }
    let rows = if entries.is_empty() { 0 } else { row + 1 };
    (pos, rows)
}

/// Colour range [lo, hi] and its ticks.
fn colour_range(values: &[f64], style: &RasterStyle) -> ([f64; 2], Vec<f64>, f64) {
    const BAR_TICKS: usize = 8;
    if let Some([a, b]) = style.range
        && a.is_finite()
        && b.is_finite()
        && b > a
    {
        let (t, step) = ticks(a, b, BAR_TICKS);
        return ([a, b], t, step);
    }
    let finite = values.iter().copied().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let (mut lo, mut hi) = match style.scale {
        Scale::Sequential => (lo.min(0.0), hi.max(0.0)),
        Scale::Diverging => {
            let m = lo.abs().max(hi.abs());
            (-m, m)
        }
    };
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        // No values, or all equal to zero: a unit range keeps the bar meaningful.
        (lo, hi) = match style.scale {
            Scale::Sequential => (0.0, 1.0),
            Scale::Diverging => (-1.0, 1.0),
        };
    }
    let step = nice_step(hi - lo, BAR_TICKS);
    // Widen to whole steps; the tolerance keeps a bound that is already a multiple (0, or a
    // value like 10 mm) from gaining a needless extra step through round-off.
    let lo = (lo / step + 1e-9).floor() * step;
    let hi = (hi / step - 1e-9).ceil() * step;
    let (t, step) = ticks(lo, hi, BAR_TICKS);
    ([lo, hi], t, step)
}

/// Draws per-field values over the grid as a colour raster with a colour bar and legend; PNG
/// bytes. `values[i]` belongs to `grid.fields[i]`; fields without an entry are drawn as "no
/// value". Never fails on odd values (NaN, infinities, no fields); errors come only from text
/// drawing or encoding.
pub fn metric_raster(
    grid: &Grid,
    values: &[FieldValue],
    style: &RasterStyle,
) -> anyhow::Result<Vec<u8>> {
    register_fonts()?;
    let lay = raster_layout(grid);
    let (cells, named) = drawn_fields(grid);
    let value_of = |i: usize| -> FieldValue {
        values.get(i).copied().unwrap_or(FieldValue {
            value: f64::NAN,
            status: FieldStatus::NoData,
            significant: false,
        })
    };
    let unit_label = if style.unit.is_empty() {
        style.quantity.clone()
    } else {
        format!("{} [{}]", style.quantity, style.unit)
    };

    // Colour range from the drawn, usable fields.
    let usable: Vec<f64> = cells
        .iter()
        .map(|&i| value_of(i))
        .filter(|f| f.missing().is_none())
        .map(|f| f.value)
        .collect();
    let ([lo, hi], bar_ticks, bar_step) = colour_range(&usable, style);
    let to_t = |v: f64| (v - lo) / (hi - lo);
    // Values one decimal finer than the colour bar's ticks.
    let value_decimals = decimals(bar_step) + 1;

    // Legend entries (only what occurs), and a summary of the extreme field.
    let mut missing_counts: HashMap<Missing, usize> = HashMap::new();
    let mut n_sig = 0;
    let mut extreme: Option<(f64, usize)> = None;
    // Hatches and outlines are drawn on cells only; named rectangles show their status in their
    // label, but take part in the search for the extreme value.
    let tagged = cells
        .iter()
        .map(|&i| (i, true))
        .chain(named.iter().map(|&i| (i, false)));
    for (i, is_cell) in tagged {
        let f = value_of(i);
        match f.missing() {
            Some(m) if is_cell => *missing_counts.entry(m).or_default() += 1,
            Some(_) => {}
            None => {
                let key = match style.scale {
                    Scale::Sequential => f.value,
                    Scale::Diverging => f.value.abs(),
                };
                if extreme.is_none_or(|(k, _)| key > k) {
                    extreme = Some((key, i));
                }
            }
        }
        if f.significant && is_cell {
            n_sig += 1;
        }
    }
    let mut entries: Vec<Entry> = Vec::new();
    let mut kinds: Vec<_> = missing_counts.into_iter().collect();
    kinds.sort();
    for (m, n) in kinds {
        entries.push(Entry::Missing(m, n));
    }
    if n_sig > 0 {
        entries.push(Entry::Significant(n_sig));
    }
    if !named.is_empty() {
        entries.push(Entry::Named);
    }
    let n_usable = cells
        .iter()
        .chain(&named)
        .filter(|&&i| value_of(i).missing().is_none())
        .count();
    let mut summary = format!(
        "{} of {} fields usable",
        n_usable,
        cells.len() + named.len()
    );
    if let Some((_, i)) = extreme {
        let v = value_of(i).value;
        let what = match style.scale {
            Scale::Sequential => "largest",
            Scale::Diverging => "largest magnitude",
        };
        summary.push_str(&format!(
            "; {what} {} {} in {}",
            fmt_num(v, value_decimals),
            style.unit,
            grid.fields[i].id
        ));
    }
    entries.push(Entry::Text(summary));

    // Picture height: title, plot, u axis, colour bar, legend rows.
    let width = lay.width as i32;
    let legend_w = width - 2 * MARGIN;
    let (flow_pos, rows) = flow(&entries, legend_w);
    let bar_top = lay.plot[3] + XAXIS_H + 8;
    let entries_top = bar_top + BAR_H + 34;
    let height = entries_top + rows * LEGEND_ROW + MARGIN;
    let mut cv = Canvas::new(width as u32, height as u32);

    // Cells.
    let [px0, py0, px1, py1] = lay.plot;
    // Cell text: larger where the nominal cell has room for it. Even sizes only: plotters puts
    // the baseline half a size below the anchor, and an odd size rounds glyphs unevenly.
    let nominal_px = [
        grid.field_size[0] * lay.px_per_m,
        grid.field_size[1] * lay.px_per_m,
    ];
    let cell_text = if nominal_px[0] >= 130.0 && nominal_px[1] >= 90.0 {
        CELL_TEXT_LARGE
    } else {
        CELL_TEXT
    };
    let mut labels: Vec<(i32, i32, String, String, Rgb)> = Vec::new();
    // Significant cells by (row, column): small cells get one outline around each connected
    // group instead of a frame each, which would turn the group into a black mesh.
    let (n_rows, n_cols) = (grid.rows(), grid.cols());
    let mut significant_at = vec![false; n_rows.saturating_mul(n_cols)];
    for &i in &cells {
        if let (true, Some(r), Some(c)) = (
            value_of(i).significant,
            grid.fields[i].row,
            grid.fields[i].col,
        ) && (r as usize) < n_rows
            && (c as usize) < n_cols
        {
            significant_at[r as usize * n_cols + c as usize] = true;
        }
    }
    let is_sig = |r: Option<u32>, c: Option<u32>, dr: i64, dc: i64| -> bool {
        match (r, c) {
            (Some(r), Some(c)) => {
                let (r, c) = (r as i64 + dr, c as i64 + dc);
                r >= 0
                    && c >= 0
                    && (r as usize) < n_rows
                    && (c as usize) < n_cols
                    && significant_at[r as usize * n_cols + c as usize]
            }
            _ => false,
        }
    };
    for &i in &cells {
        let f = value_of(i);
        let def = &grid.fields[i];
        let [x0, y0, x1, y1] = lay.span(&def.rect);
        let (w, h) = (x1 - x0, y1 - y0);
        // White 1 px gaps between cells once cells are big enough for the gap not to dominate.
        let gap = i32::from(w >= 8 && h >= 8);
        let (cx, cy) = ((x0 + x1) / 2, (y0 + y1) / 2);
        let fill = match f.missing() {
            Some(_) => NO_VALUE_GREY,
            None => colour_at(style.scale, to_t(f.value)),
        };
        let (xe, ye) = (x1 - gap, y1 - gap);
        cv.fill(x0, y0, xe, ye, fill);
        if let Some(m) = f.missing() {
            cv.hatch([x0, y0, xe, ye], (cx, cy), m.hatch(), HATCH_GREY);
        }
        // Cells under 3 px cannot carry an outline that leaves any of their colour visible.
        if f.significant && w.min(h) >= 3 {
            if w.min(h) >= 24 || def.row.is_none() {
                // Black outside, white inside: visible on dark and on light colours.
                let t = (w.min(h) / 10).clamp(1, 3);
                cv.frame(x0, y0, xe, ye, t, BLACKISH);
                if w.min(h) >= 12 {
                    cv.frame(x0 + t, y0 + t, xe - t, ye - t, 1, WHITE);
                }
            } else {
                // Only the sides facing a cell that is not significant (rows count up in v,
                // which is up in the picture). The gap is covered so the line is unbroken.
                let t = if w.min(h) >= 6 { 2 } else { 1 };
                let (r, c) = (def.row, def.col);
                if !is_sig(r, c, 1, 0) {
                    cv.fill(x0, y0, x1, y0 + t, BLACKISH);
                }
                if !is_sig(r, c, -1, 0) {
                    cv.fill(x0, y1 - t, x1, y1, BLACKISH);
                }
                if !is_sig(r, c, 0, -1) {
                    cv.fill(x0, y0, x0 + t, y1, BLACKISH);
                }
                if !is_sig(r, c, 0, 1) {
                    cv.fill(x1 - t, y0, x1, y1, BLACKISH);
                }
            }
        }
        // Two text lines, one above and one below the centre, leaving the centre pixel clear.
        let need_h = 2 * (cell_text as i32 + 6);
        if h < need_h {
            continue;
        }
        let id_w = text_width(&def.id, cell_text, false);
        let second = match f.missing() {
            Some(m) => m.short().to_string(),
            None => {
                let v = fmt_num(f.value, value_decimals);
                let with_unit = format!("{v} {}", style.unit);
                if text_width(&with_unit, cell_text, false) <= w - 8 {
                    with_unit
                } else {
                    v
                }
            }
        };
        let second_w = text_width(&second, cell_text, false);
        if id_w.max(second_w) > w - 8 {
            continue;
        }
        let ink = if luminance(fill) > 0.5 {
            BLACKISH
        } else {
            WHITE
        };
        if f.missing().is_some() {
            // A plain box under each line so the hatch does not cross the letters; both stop
            // 2 px short of the centre row.
            let bw = id_w.max(second_w) + 8;
            let half = cell_text as i32 + 3;
            cv.fill(
                cx - bw / 2,
                cy - half - 2,
                cx + bw / 2,
                cy - 2,
                NO_VALUE_GREY,
            );
            cv.fill(
                cx - bw / 2,
                cy + 3,
                cx + bw / 2,
                cy + half + 3,
                NO_VALUE_GREY,
            );
        }
        labels.push((cx, cy, def.id.clone(), second, ink));
    }
    // Named rectangles, outlined over the grid.
    let mut named_labels: Vec<(i32, i32, String)> = Vec::new();
    for &i in &named {
        let [x0, y0, x1, y1] = lay.span(&grid.fields[i].rect);
        cv.frame(x0 - 1, y0 - 1, x1 + 1, y1 + 1, 3, NAMED_OUTLINE);
        let f = value_of(i);
        let v = match f.missing() {
            Some(m) => m.short().to_string(),
            None => format!("{} {}", fmt_num(f.value, value_decimals), style.unit),
        };
        named_labels.push((x0 + 2, y0 + 2, format!("{}: {v}", grid.fields[i].id)));
    }
    // Axes: a frame around the plot and outward ticks.
    cv.frame(px0 - 1, py0 - 1, px1 + 1, py1 + 1, 1, AXIS);
    let e = lay.extent;
    let (uticks, ustep) = ticks(e.u0, e.u1, ((px1 - px0) / 90).clamp(2, 12) as usize);
    let (vticks, vstep) = ticks(e.v0, e.v1, ((py1 - py0) / 40).clamp(2, 12) as usize);
    for &u in &uticks {
        let x = lay.pixel(u, e.v0).0.round() as i32;
        cv.fill(x, py1 + 1, x + 1, py1 + 7, AXIS);
    }
    for &v in &vticks {
        let y = lay.pixel(e.u0, v).1.round() as i32;
        cv.fill(px0 - 7, y, px0 - 1, y + 1, AXIS);
    }
    // Colour bar: one column per pixel, its colour at the column's centre.
    let bar_label_w = text_width(&unit_label, AXIS_LABEL_SIZE, false);
    let bar_x0 = MARGIN + bar_label_w + 16;
    let bar_x1 = (bar_x0 + 560).min(width - MARGIN - 24).max(bar_x0 + 40);
    let bw = (bar_x1 - bar_x0) as f64;
    for x in bar_x0..bar_x1 {
        let t = ((x - bar_x0) as f64 + 0.5) / bw;
        cv.fill(
            x,
            bar_top,
            x + 1,
            bar_top + BAR_H,
            colour_at(style.scale, t),
        );
    }
    cv.frame(
        bar_x0 - 1,
        bar_top - 1,
        bar_x1 + 1,
        bar_top + BAR_H + 1,
        1,
        AXIS,
    );
    let bar_x = |v: f64| bar_x0 as f64 + (v - lo) / (hi - lo) * bw;
    for &t in &bar_ticks {
        let x = bar_x(t).round() as i32;
        cv.fill(x, bar_top + BAR_H, x + 1, bar_top + BAR_H + 6, AXIS);
    }
    // Legend swatches.
    for (e, &(row, x)) in entries.iter().zip(&flow_pos) {
        let sx = MARGIN + x;
        let sy = entries_top + row * LEGEND_ROW + (LEGEND_ROW - SWATCH_H) / 2;
        let r = [sx, sy, sx + SWATCH_W, sy + SWATCH_H];
        match e {
            Entry::Missing(m, _) => {
                cv.fill(r[0], r[1], r[2], r[3], NO_VALUE_GREY);
                cv.hatch(
                    r,
                    (sx + SWATCH_W / 2, sy + SWATCH_H / 2),
                    m.hatch(),
                    HATCH_GREY,
                );
            }
            Entry::Significant(_) => {
                cv.fill(r[0], r[1], r[2], r[3], colour_at(style.scale, 0.85));
                cv.frame(r[0], r[1], r[2], r[3], 3, BLACKISH);
                cv.frame(r[0] + 3, r[1] + 3, r[2] - 3, r[3] - 3, 1, WHITE);
            }
            Entry::Named => cv.frame(r[0], r[1], r[2], r[3], 3, NAMED_OUTLINE),
            Entry::Text(_) => {}
        }
    }

    // Text, through plotters on the same buffer.
    {
        let root = BitMapBackend::with_buffer(&mut cv.buf, (width as u32, height as u32))
            .into_drawing_area();
        let title = fit_text(&style.title, TITLE_SIZE, true, width - 2 * MARGIN);
        draw_label(
            &root,
            &title,
            width / 2,
            MARGIN + TITLE_H / 2 - 4,
            Txt(TITLE_SIZE, true, BLACKISH, Align::Centre),
        )?;
        if cells.is_empty() {
            draw_label(
                &root,
                "no fields to draw",
                (px0 + px1) / 2,
                (py0 + py1) / 2,
                Txt(AXIS_LABEL_SIZE, false, AXIS, Align::Centre),
            )?;
        }
        let ud = decimals(ustep);
        for &u in &uticks {
            let x = lay.pixel(u, e.v0).0.round() as i32;
            let s = fmt_num(u, ud);
            draw_label(
                &root,
                &s,
                x,
                py1 + 18,
                Txt(TICK_SIZE, false, AXIS, Align::Centre),
            )?;
        }
        draw_label(
            &root,
            "u [m]",
            (px0 + px1) / 2,
            py1 + 44,
            Txt(AXIS_LABEL_SIZE, false, BLACKISH, Align::Centre),
        )?;
        let vd = decimals(vstep);
        for &v in &vticks {
            let y = lay.pixel(e.u0, v).1.round() as i32;
            let s = fmt_num(v, vd);
            draw_label(
                &root,
                &s,
                px0 - 11,
                y,
                Txt(TICK_SIZE, false, AXIS, Align::Right),
            )?;
        }
        draw_label(
            &root,
            "v [m]",
            px0 - 11,
            py0 - VLABEL_H / 2 - 1,
            Txt(AXIS_LABEL_SIZE, false, BLACKISH, Align::Right),
        )?;
        for (cx, cy, id, second, ink) in &labels {
            let off = cell_text as i32 / 2 + 3;
            draw_label(
                &root,
                id,
                *cx,
                cy - off,
                Txt(cell_text, false, *ink, Align::Centre),
            )?;
            draw_label(
                &root,
                second,
                *cx,
                cy + off + 1,
                Txt(cell_text, false, *ink, Align::Centre),
            )?;
        }
        for (x, y, s) in &named_labels {
            let w = text_width(s, CELL_TEXT, true);
            root.draw(&plotters::element::Rectangle::new(
                [(*x, *y), (*x + w + 6, *y + CELL_TEXT as i32 + 6)],
                ShapeStyle::from(&plotters::style::WHITE).filled(),
            ))
            .map_err(|e| anyhow::anyhow!("drawing a label box: {e}"))?;
            let yc = *y + (CELL_TEXT as i32 + 6) / 2;
            draw_label(
                &root,
                s,
                x + 3,
                yc,
                Txt(CELL_TEXT, true, NAMED_OUTLINE, Align::Left),
            )?;
        }
        // Colour bar labels.
        let bar_mid = bar_top + BAR_H / 2;
        draw_label(
            &root,
            &unit_label,
            MARGIN,
            bar_mid,
            Txt(AXIS_LABEL_SIZE, false, BLACKISH, Align::Left),
        )?;
        let bd = decimals(bar_step);
        for &t in &bar_ticks {
            let x = bar_x(t).round() as i32;
            let s = fmt_num(t, bd);
            let s = if style.scale == Scale::Diverging && t > 0.0 {
                format!("+{s}")
            } else {
                s
            };
            let y = bar_top + BAR_H + 17;
            draw_label(&root, &s, x, y, Txt(TICK_SIZE, false, AXIS, Align::Centre))?;
        }
        for (en, &(row, x)) in entries.iter().zip(&flow_pos) {
            let sw = if matches!(en, Entry::Text(_)) {
                0
            } else {
                SWATCH_W + 8
            };
            let y = entries_top + row * LEGEND_ROW + LEGEND_ROW / 2;
            let s = en.text();
            let ink = if matches!(en, Entry::Text(_)) {
                AXIS
            } else {
                BLACKISH
            };
            draw_label(
                &root,
                &s,
                MARGIN + x + sw,
                y,
                Txt(LEGEND_SIZE, false, ink, Align::Left),
            )?;
        }
        root.present()
            .map_err(|e| anyhow::anyhow!("finishing the raster: {e}"))?;
    }
    cv.png()
}

// ---------------------------------------------------------------------------------------------
// Trend plot

/// One field's series for a trend plot.
#[derive(Debug, Clone)]
pub struct PlotSeries {
    /// Field id (the legend label).
    pub field: String,
    /// (acquisition time, value) in time order.
    pub points: Vec<(DateTime<Utc>, f64)>,
    /// The Sen line: slope per year, value at `sen_t0`, and the slope's 95 % interval per year.
    pub sen: Option<SenLine>,
}

/// A Theil–Sen line to draw with its confidence band.
#[derive(Debug, Clone, Copy)]
pub struct SenLine {
    /// Time the intercept refers to.
    pub t0: DateTime<Utc>,
    /// Value of the line at `t0`.
    pub value_at_t0: f64,
    /// Slope, units per year.
    pub slope_per_year: f64,
    /// 95 % interval of the slope, per year.
    pub ci_per_year: [f64; 2],
}

impl SenLine {
    fn finite(&self) -> bool {
        self.value_at_t0.is_finite() && self.slope_per_year.is_finite()
    }

    /// Value at `t` with slope `k` per year through the anchor.
    fn at(&self, t: DateTime<Utc>, k: f64) -> f64 {
        self.value_at_t0 + k * years(t - self.t0)
    }
}

/// Seconds per (Julian) year: slopes are per 365.25 days.
const SECONDS_PER_YEAR: f64 = 365.25 * 86_400.0;

fn years(d: Duration) -> f64 {
    d.num_milliseconds() as f64 / 1000.0 / SECONDS_PER_YEAR
}

/// Series colours (the Okabe–Ito set without its yellow, which is unreadable on white), then
/// repeated with other markers.
const SERIES: [Rgb; 7] = [
    [0, 114, 178],
    [213, 94, 0],
    [0, 158, 115],
    [204, 121, 167],
    [230, 159, 0],
    [86, 180, 233],
    [0, 0, 0],
];

/// The unit inside "[...]" of an axis label, for slope texts.
fn bracket_unit(label: &str) -> Option<&str> {
    let a = label.rfind('[')?;
    let b = label[a..].find(']')? + a;
    let u = label[a + 1..b].trim();
    (!u.is_empty()).then_some(u)
}

/// Clips a polygon in (x, y) to y ∈ [lo, hi] (Sutherland–Hodgman against two horizontal lines).
fn clip_y(poly: &[(f64, f64)], lo: f64, hi: f64) -> Vec<(f64, f64)> {
    let clip = |pts: &[(f64, f64)], inside: &dyn Fn(f64) -> bool, edge: f64| {
        let mut out = Vec::with_capacity(pts.len() + 2);
        for k in 0..pts.len() {
            let p = pts[k];
            let q = pts[(k + 1) % pts.len()];
            let (pi, qi) = (inside(p.1), inside(q.1));
            if pi {
                out.push(p);
            }
            if pi != qi && q.1 != p.1 {
                let s = (edge - p.1) / (q.1 - p.1);
                out.push((p.0 + s * (q.0 - p.0), edge));
            }
        }
        out
    };
    let a = clip(poly, &|y| y >= lo, lo);
    clip(&a, &|y| y <= hi, hi)
}

/// The value axis of the trend plot: linear, with the ticks chosen here (so their labels can be
/// given exactly the decimals the step needs).
struct ValueAxis {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
}

impl Ranged for ValueAxis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let t = (v - self.lo) / (self.hi - self.lo);
        let t = if t.is_finite() {
            t.clamp(-1.0, 2.0)
        } else {
            0.5
        };
        limit.0 + ((limit.1 - limit.0) as f64 * t).round() as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        // Light (minor) grid lines are not drawn; bold ones and labels at the ticks.
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

/// Ticks on the time axis at round times (whole hours, days, month or year starts in UTC), at
/// most `max` of them, and the label format that suits their spacing.
fn time_ticks(
    lo: DateTime<Utc>,
    hi: DateTime<Utc>,
    max: usize,
) -> (Vec<DateTime<Utc>>, &'static str) {
    let max = max.max(2);
    // Fixed steps, seconds: 1, 2, 3, 6, 12 h; 1, 2, 7, 14 days.
    const H: i64 = 3600;
    const D: i64 = 86_400;
    for (step, fmt) in [
        (H, "%m-%d %H:%M"),
        (2 * H, "%m-%d %H:%M"),
        (3 * H, "%m-%d %H:%M"),
        (6 * H, "%m-%d %H:%M"),
        (12 * H, "%m-%d %H:%M"),
        (D, "%Y-%m-%d"),
        (2 * D, "%Y-%m-%d"),
        (7 * D, "%Y-%m-%d"),
        (14 * D, "%Y-%m-%d"),
    ] {
        let (a, b) = (lo.timestamp(), hi.timestamp());
        if (b - a) / step + 1 > max as i64 {
            continue;
        }
        let first = a.div_euclid(step) + i64::from(a.rem_euclid(step) != 0);
        let t: Vec<_> = (0..=max as i64)
            .map(|k| (first + k) * step)
            .take_while(|&x| x <= b)
            .filter_map(|x| DateTime::from_timestamp(x, 0))
            .collect();
        return (t, fmt);
    }
    // Month starts every 1, 2, 3, 6 months, then every 1, 2, 5, 10, … years.
    let month_index = |t: DateTime<Utc>| t.year() as i64 * 12 + t.month0() as i64;
    let (ma, mb) = (month_index(lo), month_index(hi));
    let mut step = 1i64;
    let mut k = 0;
    loop {
        if (mb - ma) / step < max as i64 {
            break;
        }
        step = [
            1, 2, 3, 6, 12, 24, 60, 120, 240, 600, 1200, 2400, 6000, 12000,
        ]
        .get(k + 1)
        .copied()
        .unwrap_or(step * 10);
        k += 1;
    }
    let fmt = if step >= 12 { "%Y" } else { "%Y-%m" };
    let first = ma.div_euclid(step) * step;
    let t: Vec<_> = (0..=max as i64 + 1)
        .map(|j| first + j * step)
        .take_while(|&m| m <= mb)
        .filter_map(|m| {
            let (y, mo) = (m.div_euclid(12), m.rem_euclid(12) as u32 + 1);
            Utc.with_ymd_and_hms(i32::try_from(y).ok()?, mo, 1, 0, 0, 0)
                .single()
        })
        .filter(|&t| t >= lo && t <= hi)
        .collect();
    (t, fmt)
}

/// Draws trend series (value over time, with Sen lines and bands); PNG bytes.
/// `unit` labels the value axis (e.g. `"change N [m]"`).
pub fn trend_plot(series: &[PlotSeries], title: &str, unit: &str) -> anyhow::Result<Vec<u8>> {
    register_fonts()?;
    const W: u32 = 1200;
    const H: u32 = 680;
    const LEGEND_W: u32 = 330;
    let mut buf = vec![255u8; W as usize * H as usize * 3];
    let pe = |e: &dyn std::fmt::Display| anyhow::anyhow!("drawing the trend plot: {e}");

    // Finite points per series, sorted by time.
    let pts: Vec<Vec<(DateTime<Utc>, f64)>> = series
        .iter()
        .map(|s| {
            let mut p: Vec<_> = s
                .points
                .iter()
                .copied()
                .filter(|p| p.1.is_finite())
                .collect();
            p.sort_by_key(|p| p.0);
            p
        })
        .collect();
    // Time span: all points, and the anchors of Sen lines.
    let mut times: Vec<DateTime<Utc>> = pts.iter().flatten().map(|p| p.0).collect();
    times.extend(
        series
            .iter()
            .filter_map(|s| s.sen)
            .filter(|l| l.finite())
            .map(|l| l.t0),
    );
    let t_range = times.iter().min().copied().zip(times.iter().max().copied());
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, H)).into_drawing_area();
        let title = fit_text(title, TITLE_SIZE, true, W as i32 - 2 * MARGIN);
        draw_label(
            &root,
            &title,
            W as i32 / 2,
            MARGIN + TITLE_H / 2 - 4,
            Txt(TITLE_SIZE, true, BLACKISH, Align::Centre),
        )?;
        let Some((t_min, t_max)) = t_range else {
            draw_label(
                &root,
                "no finite values to plot",
                W as i32 / 2,
                H as i32 / 2,
                Txt(AXIS_LABEL_SIZE, false, AXIS, Align::Centre),
            )?;
            root.present().map_err(|e| pe(&e))?;
            drop(root);
            return encode_png(&buf, W, H);
        };
        // Pad the span by 4 % (a day at least) so end markers are not cut by the axes.
        let span = (t_max - t_min).max(Duration::zero());
        let pad = (span / 25).max(Duration::days(1));
        let (t_lo, t_hi) = (t_min - pad, t_max + pad);
        // Per series, the time extent of its Sen line: its points', else the whole span.
        let sen_ext = |i: usize| -> (DateTime<Utc>, DateTime<Utc>) {
            match (pts[i].first(), pts[i].last()) {
                (Some(a), Some(b)) => (a.0, b.0),
                _ => (t_min, t_max),
            }
        };
        // Value range: points and Sen lines at their ends (bands are clipped to it).
        let mut ys: Vec<f64> = pts.iter().flatten().map(|p| p.1).collect();
        for (i, s) in series.iter().enumerate() {
            if let Some(l) = s.sen.filter(SenLine::finite) {
                let (a, b) = sen_ext(i);
                ys.extend([l.at(a, l.slope_per_year), l.at(b, l.slope_per_year)]);
            }
        }
        ys.retain(|y| y.is_finite());
        let (mut y_lo, mut y_hi) = ys
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &y| {
                (l.min(y), h.max(y))
            });
        if !(y_lo.is_finite() && y_hi.is_finite()) {
            (y_lo, y_hi) = (-1.0, 1.0);
        }
        let dy = y_hi - y_lo;
        let pad_y = if dy > 0.0 {
            dy * 0.08
        } else if y_lo != 0.0 {
            y_lo.abs() * 0.1
        } else {
            1.0
        };
        let (y_lo, y_hi) = (y_lo - pad_y, y_hi + pad_y);
        let (yticks, ystep) = ticks(y_lo, y_hi, 8);
        let yd = decimals(ystep);
        let (tticks, fmt) = time_ticks(t_lo, t_hi, 7);

        let (chart_area, legend_area) = root.split_horizontally(W - LEGEND_W);
        let mut chart = ChartBuilder::on(&chart_area)
            .margin(MARGIN as u32)
            .margin_top(MARGIN as u32 + TITLE_H as u32 + 8)
            .x_label_area_size(58)
            .y_label_area_size(96)
            .build_cartesian_2d(
                (t_lo..t_hi).with_key_points(tticks),
                ValueAxis {
                    lo: y_lo,
                    hi: y_hi,
                    ticks: yticks,
                },
            )
            .map_err(|e| pe(&e))?;
        let x_fmt = |d: &DateTime<Utc>| d.format(fmt).to_string();
        let y_fmt = |v: &f64| fmt_num(*v, yd);
        let grid_light = RGBColor(255, 255, 255).mix(0.0);
        let grid_bold = RGBColor(222, 222, 222);
        chart
            .configure_mesh()
            .light_line_style(grid_light)
            .bold_line_style(grid_bold)
            .axis_style(rgb(AXIS))
            .x_labels(6)
            .y_labels(8)
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt)
            .x_desc("acquisition time (UTC)")
            .y_desc(unit)
            .label_style(font(TICK_SIZE, false).color(&rgb(AXIS)))
            .axis_desc_style(font(AXIS_LABEL_SIZE, false).color(&rgb(BLACKISH)))
            .draw()
            .map_err(|e| pe(&e))?;

        let secs = |t: DateTime<Utc>| (t - t_lo).num_milliseconds() as f64 / 1000.0;
        let from_secs = |s: f64| t_lo + Duration::milliseconds((s * 1000.0).round() as i64);
        // Bands first, so lines and markers stay on top of every band.
        for (i, s) in series.iter().enumerate() {
            let Some(l) = s.sen.filter(SenLine::finite) else {
                continue;
            };
            let [k_lo, k_hi] = l.ci_per_year;
            if !(k_lo.is_finite() && k_hi.is_finite()) {
                continue;
            }
            let c = rgb(SERIES[i % SERIES.len()]);
            let (a, b) = sen_ext(i);
            // The fan: between the lines with the low and high slope through the anchor, split
            // at the anchor where it lies inside, so each piece is a simple polygon.
            let mut cuts = vec![a];
            if l.t0 > a && l.t0 < b {
                cuts.push(l.t0);
            }
            cuts.push(b);
            for w in cuts.windows(2) {
                let (p, q) = (w[0], w[1]);
                let poly = [
                    (secs(p), l.at(p, k_lo)),
                    (secs(q), l.at(q, k_lo)),
                    (secs(q), l.at(q, k_hi)),
                    (secs(p), l.at(p, k_hi)),
                ];
                let clipped = clip_y(&poly, y_lo, y_hi);
                if clipped.len() >= 3 {
                    let poly: Vec<(DateTime<Utc>, f64)> =
                        clipped.iter().map(|&(x, y)| (from_secs(x), y)).collect();
                    chart
                        .draw_series(std::iter::once(Polygon::new(poly, c.mix(0.14).filled())))
                        .map_err(|e| pe(&e))?;
                }
            }
        }
        for (i, s) in series.iter().enumerate() {
            let c = rgb(SERIES[i % SERIES.len()]);
            let marker = (i / SERIES.len()) % 3;
            if let Some(l) = s.sen.filter(SenLine::finite) {
                let (a, b) = sen_ext(i);
                let line = vec![
                    (a, l.at(a, l.slope_per_year)),
                    (b, l.at(b, l.slope_per_year)),
                ];
                chart
                    .draw_series(std::iter::once(PathElement::new(line, c.stroke_width(3))))
                    .map_err(|e| pe(&e))?;
            }
            let p = &pts[i];
            chart
                .draw_series(LineSeries::new(
                    p.iter().copied(),
                    c.mix(0.55).stroke_width(1),
                ))
                .map_err(|e| pe(&e))?;
            match marker {
                0 => chart.draw_series(
                    p.iter()
                        .map(|&q| Circle::new(q, 5, ShapeStyle::from(&c).filled())),
                ),
                1 => chart.draw_series(
                    p.iter()
                        .map(|&q| TriangleMarker::new(q, 6, ShapeStyle::from(&c).filled())),
                ),
                _ => chart.draw_series(
                    p.iter()
                        .map(|&q| Cross::new(q, 5, ShapeStyle::from(&c).stroke_width(2))),
                ),
            }
            .map_err(|e| pe(&e))?;
        }

        // Legend column.
        let lx = 12;
        let mut y = MARGIN + TITLE_H + 20;
        let row_h = 66;
        let slope_unit = bracket_unit(unit).unwrap_or("units");
        let max_rows = ((H as i32 - y - 60) / row_h).max(1) as usize;
        let shown = if series.len() > max_rows {
            max_rows - 1
        } else {
            series.len()
        };
        for (i, s) in series.iter().enumerate().take(shown) {
            let c = rgb(SERIES[i % SERIES.len()]);
            let marker = (i / SERIES.len()) % 3;
            let yc = y + 8;
            legend_area
                .draw(&PathElement::new(
                    vec![(lx, yc), (lx + 34, yc)],
                    c.stroke_width(3),
                ))
                .map_err(|e| pe(&e))?;
            let m = (lx + 17, yc);
            match marker {
                0 => legend_area.draw(&Circle::new(m, 5, ShapeStyle::from(&c).filled())),
                1 => legend_area.draw(&TriangleMarker::new(m, 6, ShapeStyle::from(&c).filled())),
                _ => legend_area.draw(&Cross::new(m, 5, ShapeStyle::from(&c).stroke_width(2))),
            }
            .map_err(|e| pe(&e))?;
            let name = fit_text(&s.field, LEGEND_SIZE, true, LEGEND_W as i32 - lx - 60);
            draw_label(
                &legend_area,
                &name,
                lx + 44,
                yc,
                Txt(LEGEND_SIZE, true, BLACKISH, Align::Left),
            )?;
            let (line2, line3) = match s.sen.filter(SenLine::finite) {
                Some(l) => {
                    let [a, b] = l.ci_per_year;
                    let d = sig_decimals(l.slope_per_year.abs().max(a.abs()).max(b.abs()));
                    (
                        format!("slope {} {slope_unit}/yr", signed(l.slope_per_year, d)),
                        format!("95 %: {} … {}", signed(a, d), signed(b, d)),
                    )
                }
                None => (
                    format!("{} epochs, no trend line", pts[i].len()),
                    String::new(),
                ),
            };
            for (k, line) in [line2, line3].iter().enumerate() {
                let line = fit_text(line, 14, false, LEGEND_W as i32 - lx - 50);
                let yl = yc + 19 * (k as i32 + 1);
                draw_label(
                    &legend_area,
                    &line,
                    lx + 44,
                    yl,
                    Txt(14, false, AXIS, Align::Left),
                )?;
            }
            y += row_h;
        }
        if shown < series.len() {
            let s = format!("… and {} more fields", series.len() - shown);
            draw_label(
                &legend_area,
                &s,
                lx + 44,
                y + 8,
                Txt(LEGEND_SIZE, false, AXIS, Align::Left),
            )?;
            y += row_h;
        }
        if series.iter().any(|s| s.sen.is_some_and(|l| l.finite())) {
            let yc = y + 10;
            let grey = RGBColor(90, 90, 90);
            legend_area
                .draw(&Polygon::new(
                    vec![(lx, yc - 1), (lx + 34, yc - 9), (lx + 34, yc + 9)],
                    grey.mix(0.2).filled(),
                ))
                .map_err(|e| pe(&e))?;
            legend_area
                .draw(&PathElement::new(
                    vec![(lx, yc), (lx + 34, yc)],
                    grey.stroke_width(3),
                ))
                .map_err(|e| pe(&e))?;
            draw_label(
                &legend_area,
                "Sen line, 95 % slope band",
                lx + 44,
                yc,
                Txt(14, false, AXIS, Align::Left),
            )?;
        }
        root.present().map_err(|e| pe(&e))?;
    }
    encode_png(&buf, W, H)
}

/// A number with `d` decimals and an explicit sign.
fn signed(v: f64, d: usize) -> String {
    let s = fmt_num(v, d);
    if v > 0.0 && !s.starts_with('-') && s.chars().any(|c| c.is_ascii_digit() && c != '0') {
        format!("+{s}")
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_ticks_are_round_and_cover_the_range() {
        let (t, step) = ticks(0.0, 100.0, 10);
        assert_eq!(step, 10.0);
        assert_eq!(t.len(), 11);
        let (t, step) = ticks(0.0, 0.37, 4);
        assert_eq!(step, 0.1);
        assert_eq!(t.len(), 4);
        assert_eq!(decimals(step), 1);
        assert!(ticks(f64::NAN, 1.0, 4).0.is_empty());
    }

    #[test]
    fn minus_zero_is_printed_as_zero() {
        assert_eq!(fmt_num(-0.0001, 2), "0.00");
        assert_eq!(fmt_num(-1.5, 1), "-1.5");
    }

    #[test]
    fn clipping_keeps_the_inside() {
        let sq = [(0.0, -1.0), (1.0, -1.0), (1.0, 3.0), (0.0, 3.0)];
        let c = clip_y(&sq, 0.0, 2.0);
        assert!(c.iter().all(|p| p.1 >= 0.0 && p.1 <= 2.0));
        assert_eq!(c.len(), 4);
    }

    #[test]
    fn bracket_unit_is_found() {
        assert_eq!(bracket_unit("change N [m]"), Some("m"));
        assert_eq!(bracket_unit("change N"), None);
    }
}
