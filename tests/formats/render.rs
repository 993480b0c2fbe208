#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The PNG pictures: decoded and sampled pixel by pixel.
//!
//! Grids and comparisons are built by hand with known values; the tests find cells through
//! `raster_layout` and check what the picture shows there against plotters' own viridis map (not
//! the module's), or against plain properties (grey has equal channels, blue has more blue than
//! red). Set `RENDER_EXAMPLES_DIR` to keep example pictures for a look.

use std::path::PathBuf;

use chrono::{DateTime, Duration, TimeZone, Utc};
use damwatch::cluster::{
    CompareParams, Comparison, FieldComparison, FieldStatus, Frame, Grid, Layout, Orientation,
    Rect, grid::NamedRect,
};
use damwatch::render::{
    self, FieldValue, Metric, PlotSeries, RasterStyle, Scale, SenLine, raster_layout,
};
use plotters::style::colors::colormaps::{ColorMap, ViridisRGB};

/// A frame of `su` × `sv` metres (a vertical wall along world x).
fn frame(su: f64, sv: f64) -> Frame {
    Frame {
        origin: [0.0; 3],
        u: [1.0, 0.0, 0.0],
        v: [0.0, 0.0, 1.0],
        w: [0.0, -1.0, 0.0],
        orientation: Orientation::XPlusY,
        size: [su, sv],
        plane_rms_m: 0.0,
    }
}

fn grid(su: f64, sv: f64, du: f64, dv: f64) -> Grid {
    let mut layout = Layout::square(du);
    layout.field_size = [du, dv];
    Grid::new(&frame(su, sv), &layout).unwrap()
}

fn field(id: &str, status: FieldStatus, change_n_m: f64, significant: bool) -> FieldComparison {
    FieldComparison {
        id: id.to_string(),
        status,
        reason: String::new(),
        angle_gon: 0.0,
        tilt_u_gon: 0.0,
        tilt_v_gon: 0.0,
        centroid_distance_m: change_n_m,
        offset_m: change_n_m,
        change_n_m,
        diagonal_m: 1.0,
        sigma_tilt_u_gon: 0.0,
        sigma_tilt_v_gon: 0.0,
        sigma_offset_m: 0.0,
        lod95_change_n_m: 0.0,
        chi2: 0.0,
        significant,
        c2c: None,
    }
}

/// A comparison with `f(i)` = (status, change N in metres, significant) for field i.
fn comparison(g: &Grid, f: impl Fn(usize) -> (FieldStatus, f64, bool)) -> Comparison {
    Comparison {
        params: CompareParams::default(),
        fields: g
            .fields
            .iter()
            .enumerate()
            .map(|(i, d)| {
                let (s, v, sig) = f(i);
                field(&d.id, s, v, sig)
            })
            .collect(),
    }
}

struct Image {
    w: u32,
    h: u32,
    rgb: Vec<u8>,
}

impl Image {
    fn px(&self, x: i32, y: i32) -> [u8; 3] {
        assert!(x >= 0 && y >= 0 && (x as u32) < self.w && (y as u32) < self.h);
        let i = (y as usize * self.w as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
}

fn decode(png_bytes: &[u8]) -> Image {
    let dec = png::Decoder::new(png_bytes);
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    Image {
        w: info.width,
        h: info.height,
        rgb: buf,
    }
}

/// Keeps an example picture when `RENDER_EXAMPLES_DIR` is set.
fn keep(name: &str, png_bytes: &[u8]) {
    if let Some(dir) = std::env::var_os("RENDER_EXAMPLES_DIR") {
        let p = PathBuf::from(dir).join(name);
        std::fs::write(&p, png_bytes).unwrap();
        println!("wrote {}", p.display());
    }
}

/// Centre pixel of field `i` in the picture.
fn centre_px(g: &Grid, i: usize) -> (i32, i32) {
    let lay = raster_layout(g);
    let [u, v] = g.fields[i].centre();
    let (x, y) = lay.pixel(u, v);
    (x.floor() as i32, y.floor() as i32)
}

/// Position along plotters' viridis map whose colour is nearest to `c`, and that distance
/// (sum of absolute channel differences).
fn viridis_position(c: [u8; 3]) -> (f64, i32) {
    (0..=1000)
        .map(|k| {
            let t = k as f64 / 1000.0;
            let m = ViridisRGB.get_color(t as f32);
            let d = (m.0 as i32 - c[0] as i32).abs()
                + (m.1 as i32 - c[1] as i32).abs()
                + (m.2 as i32 - c[2] as i32).abs();
            (t, d)
        })
        .min_by_key(|&(_, d)| d)
        .unwrap()
}

fn is_neutral_grey(c: [u8; 3]) -> bool {
    // Equal channels (no hue), and neither white (the background) nor near black (text, axes).
    c[0] == c[1] && c[1] == c[2] && (100..=220).contains(&c[0])
}

#[test]
fn change_n_raster_maps_values_along_the_colour_map() {
    // 10 m × 4 m, 2 m fields: 5 columns × 2 rows. Field i has change N = i mm, except field 3
    // (no data) and field 7 (rejected); field 9 is significant.
    let g = grid(10.0, 4.0, 2.0, 2.0);
    assert_eq!(g.n_cells, 10);
    let c = comparison(&g, |i| match i {
        3 => (FieldStatus::NoData, f64::NAN, false),
        7 => (FieldStatus::Rejected, 0.0, false),
        _ => (FieldStatus::Ok, i as f64 * 1e-3, i == 9),
    });
    let png_bytes = render::change_n_raster(&g, &c, "change N test").unwrap();
    keep("raster_small.png", &png_bytes);
    let img = decode(&png_bytes);
    let lay = raster_layout(&g);
    assert_eq!(img.w, lay.width);
    // The picture holds the plot, and a legend below it.
    assert!(img.h as i32 > lay.plot[3] + 60, "height {}", img.h);
    // True aspect: 10 m × 4 m at the same scale on both axes. Each plot edge is a whole pixel,
    // so each side is within half a pixel of the extent times the scale.
    let pw = (lay.plot[2] - lay.plot[0]) as f64;
    let ph = (lay.plot[3] - lay.plot[1]) as f64;
    assert!((pw - 10.0 * lay.px_per_m).abs() <= 0.5);
    assert!((ph - 4.0 * lay.px_per_m).abs() <= 0.5);

    for i in [3, 7] {
        let (x, y) = centre_px(&g, i);
        let p = img.px(x, y);
        assert!(
            is_neutral_grey(p),
            "field {i} centre {p:?} is not neutral grey"
        );
    }
    let mut last = -1.0;
    for i in [0, 1, 2, 4, 5, 6, 8, 9] {
        let (x, y) = centre_px(&g, i);
        let p = img.px(x, y);
        let (t, d) = viridis_position(p);
        // The fill is the map's colour at some position; the map is stored as 8-bit anchors and
        // interpolated in f32, so the colour at the position the test finds on its 1/1000 grid
        // differs by at most a few units in total (one step moves a channel by at most
        // (254 − 160)/1000·7 ≈ 0.7, plus rounding: ≤ 1 per channel).
        assert!(
            d <= 6,
            "field {i} centre {p:?} is not on the map (distance {d})"
        );
        // 1 mm more is at least a tenth of the 0–9 mm range further along: far beyond the
        // 1/1000 inversion step.
        assert!(
            t > last + 0.05,
            "field {i}: map position {t} not beyond {last}"
        );
        last = t;
    }
    // The significant field 9 is outlined: the pixel at its inner edge is near black.
    let r = lay_span(&g, 9);
    let p = img.px(r[0], (r[1] + r[3]) / 2);
    assert!(p.iter().all(|&c| c < 60), "outline pixel {p:?}");
    // Field 8, not significant, has its own fill at the same place.
    let r8 = lay_span(&g, 8);
    let p8 = img.px(r8[0] + 1, (r8[1] + r8[3]) / 2);
    assert!(p8.iter().any(|&c| c > 60), "unflagged field edge {p8:?}");
}

/// Pixel rectangle of field i from the layout (edges rounded like the renderer's tiling).
fn lay_span(g: &Grid, i: usize) -> [i32; 4] {
    let lay = raster_layout(g);
    let r = g.fields[i].rect;
    let (a, b) = lay.pixel(r.u0, r.v1);
    let (c, d) = lay.pixel(r.u1, r.v0);
    [
        a.round() as i32,
        b.round() as i32,
        c.round() as i32,
        d.round() as i32,
    ]
}

/// Bounding box of the 4-connected region of neutral-grey pixels around (x, y).
fn grey_region(img: &Image, x: i32, y: i32) -> [i32; 4] {
    let grey = |c: [u8; 3]| c[0] == c[1] && c[1] == c[2] && (80..=200).contains(&c[0]);
    let mut seen = vec![false; (img.w * img.h) as usize];
    let mut stack = vec![(x, y)];
    let mut bb = [x, y, x, y];
    while let Some((x, y)) = stack.pop() {
        if x < 0 || y < 0 || x >= img.w as i32 || y >= img.h as i32 {
            continue;
        }
        let k = (y as u32 * img.w + x as u32) as usize;
        if seen[k] || !grey(img.px(x, y)) {
            continue;
        }
        seen[k] = true;
        bb = [bb[0].min(x), bb[1].min(y), bb[2].max(x), bb[3].max(y)];
        stack.extend([(x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)]);
    }
    bb
}

/// One no-data field covering the whole structure; returns measured width / height of its grey
/// region, and the true ratio.
fn measured_aspect(su: f64, sv: f64) -> (f64, f64, u32, u32) {
    let g = grid(su, sv, su, sv);
    assert_eq!(g.n_cells, 1);
    let c = comparison(&g, |_| (FieldStatus::NoData, f64::NAN, false));
    let png_bytes = render::change_n_raster(&g, &c, "aspect").unwrap();
    keep(&format!("aspect_{su}x{sv}.png"), &png_bytes);
    let img = decode(&png_bytes);
    let (x, y) = centre_px(&g, 0);
    assert!(is_neutral_grey(img.px(x, y)));
    let bb = grey_region(&img, x, y);
    let w = (bb[2] - bb[0] + 1) as f64;
    let h = (bb[3] - bb[1] + 1) as f64;
    (w, h, img.w, img.h)
}

#[test]
fn very_wide_and_very_tall_structures_keep_their_aspect() {
    for (su, sv) in [(200.0, 5.0), (5.0, 200.0), (100.0, 20.0)] {
        let (w, h, iw, ih) = measured_aspect(su, sv);
        // Each edge of the cell is rounded to a whole pixel (±0.5 px each side, ±1 px per
        // side length) and a 1 px white gap may separate the cell from its neighbours on the
        // right and bottom: the true side lengths are the measured ones plus 0 to 2 px.
        let (lo_w, hi_w) = (w, w + 2.0);
        let (lo_h, hi_h) = (h, h + 2.0);
        let ratio = su / sv;
        assert!(
            lo_w / hi_h <= ratio && ratio <= hi_w / lo_h,
            "{su} m × {sv} m drawn as {w} × {h} px (picture {iw} × {ih})"
        );
        // Not a sliver of the picture: the longer side takes most of the available size.
        assert!(w.max(h) >= 600.0, "{su} × {sv}: {w} × {h} px");
        // Everything fits in a picture an e-mail can show.
        assert!(iw <= 1400 && ih <= 1100, "picture {iw} × {ih}");
    }
}

#[test]
fn a_wall_with_mixed_fields_renders() {
    // A 100 m × 20 m wall in 2.5 m fields (40 × 8) with a narrower last row: a bulge around
    // u = 60 m, a strip without data at the bottom, some rejected and one error field.
    let g = grid(100.0, 21.0, 2.5, 2.5);
    let cols = g.cols();
    let c = comparison(&g, |i| {
        let (r, col) = (i / cols, i % cols);
        let (u, v) = (col as f64 * 2.5 + 1.25, r as f64 * 2.5 + 1.25);
        let bulge = 0.012 * (-((u - 60.0) / 12.0).powi(2) - ((v - 12.0) / 5.0).powi(2)).exp();
        match (r, col) {
            (0, 10..=14) => (FieldStatus::NoData, f64::NAN, false),
            (7, 3) | (6, 30) => (FieldStatus::Rejected, 0.0, false),
            (2, 38) => (FieldStatus::Error, 2.0, false),
            _ => (FieldStatus::Ok, 0.0008 + bulge, bulge > 0.006),
        }
    });
    let png_bytes = render::change_n_raster(&g, &c, "change N: epoch 2024-05 vs 2023-05").unwrap();
    keep("raster_wall.png", &png_bytes);
    let img = decode(&png_bytes);
    let lay = raster_layout(&g);
    assert_eq!(img.w, lay.width);
    // The error field is grey, its neighbour is on the map.
    let (x, y) = centre_px(&g, 2 * cols + 38);
    assert!(is_neutral_grey(img.px(x, y)));
    let (x, y) = centre_px(&g, 2 * cols + 37);
    assert!(viridis_position(img.px(x, y)).1 <= 6);
}

#[test]
fn odd_values_and_odd_grids_do_not_panic() {
    let g = grid(6.0, 4.0, 2.0, 2.0);
    let odd = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e300,
        -1e300,
        0.0,
    ];
    let c = comparison(&g, |i| (FieldStatus::Ok, odd[i % odd.len()], i % 2 == 0));
    let png_bytes = render::change_n_raster(&g, &c, "odd values").unwrap();
    let img = decode(&png_bytes);
    // The NaN and infinite fields are grey, like fields without data.
    for i in [0, 1, 2] {
        let (x, y) = centre_px(&g, i);
        assert!(is_neutral_grey(img.px(x, y)), "field {i}");
    }
    // All NaN.
    let c = comparison(&g, |_| (FieldStatus::Ok, f64::NAN, false));
    decode(&render::change_n_raster(&g, &c, "all NaN").unwrap());
    // One field.
    let g1 = grid(3.0, 2.0, 5.0, 5.0);
    assert_eq!(g1.fields.len(), 1);
    let c = comparison(&g1, |_| (FieldStatus::Ok, 0.004, true));
    decode(&render::change_n_raster(&g1, &c, "one field").unwrap());
    // A comparison that lacks fields or has others than the grid.
    let c = Comparison {
        params: CompareParams::default(),
        fields: vec![field("nonexistent", FieldStatus::Ok, 0.1, false)],
    };
    decode(&render::change_n_raster(&g, &c, "mismatch").unwrap());
    // Zero fields, and fields with non-finite or inverted rectangles.
    let mut empty = g.clone();
    empty.fields.clear();
    empty.n_cells = 0;
    let c = Comparison {
        params: CompareParams::default(),
        fields: vec![],
    };
    decode(&render::change_n_raster(&empty, &c, "no fields").unwrap());
    let mut broken = g.clone();
    broken.fields[0].rect.u1 = f64::NAN;
    broken.fields[1].rect = Rect {
        u0: 5.0,
        v0: 0.0,
        u1: 1.0,
        v1: 2.0,
    };
    broken.fields[2].rect.v1 = f64::INFINITY;
    let c = comparison(&broken, |i| (FieldStatus::Ok, i as f64 * 1e-3, false));
    decode(&render::change_n_raster(&broken, &c, "broken rectangles").unwrap());
    // A single degenerate (zero-area) rectangle.
    let mut flat = g1.clone();
    flat.fields[0].rect = Rect {
        u0: 1.0,
        v0: 1.0,
        u1: 1.0,
        v1: 1.0,
    };
    let c = comparison(&flat, |_| (FieldStatus::Ok, 0.001, false));
    decode(&render::change_n_raster(&flat, &c, "degenerate").unwrap());
    // A very long title.
    let title = "x".repeat(5000);
    decode(&render::change_n_raster(&g, &c, &title).unwrap());
}

#[test]
fn signed_metrics_use_a_diverging_map_centred_on_zero() {
    // Three 2 m fields in a row: offsets −5, 0 and +5 mm.
    let g = grid(6.0, 2.0, 2.0, 2.0);
    let mm = [-5.0, 0.0, 5.0];
    let c = comparison(&g, |i| (FieldStatus::Ok, mm[i] * 1e-3, false));
    let png_bytes = render::comparison_raster(&g, &c, Metric::Offset, "offset").unwrap();
    keep("raster_offset.png", &png_bytes);
    let img = decode(&png_bytes);
    let neg = img.px(centre_px(&g, 0).0, centre_px(&g, 0).1);
    let zero = img.px(centre_px(&g, 1).0, centre_px(&g, 1).1);
    let pos = img.px(centre_px(&g, 2).0, centre_px(&g, 2).1);
    assert!(
        neg[2] as i32 > neg[0] as i32 + 60,
        "negative is blue: {neg:?}"
    );
    assert!(
        pos[0] as i32 > pos[2] as i32 + 60,
        "positive is red: {pos:?}"
    );
    // Zero is the map's light centre: every channel high and nearly equal.
    assert!(
        zero.iter().all(|&c| c > 220),
        "zero is near white: {zero:?}"
    );
    // Equal magnitudes are equally far from the centre: the two ends mirror each other.
    let dist = |a: [u8; 3]| {
        a.iter()
            .zip(zero)
            .map(|(&x, y)| (x as i32 - y as i32).abs())
            .sum::<i32>()
    };
    assert!(dist(neg) > 150 && dist(pos) > 150, "{neg:?} {pos:?}");

    // The generic entry point with a fixed range: a value beyond it takes the end colour.
    let values = [-50.0, 0.0, 50.0].map(|v| FieldValue {
        value: v,
        status: FieldStatus::Ok,
        significant: false,
    });
    let style = RasterStyle {
        title: "tilt".into(),
        quantity: "tilt about u".into(),
        unit: "gon".into(),
        scale: Scale::Diverging,
        range: Some([-5.0, 5.0]),
    };
    let img2 = decode(&render::metric_raster(&g, &values, &style).unwrap());
    let neg2 = img2.px(centre_px(&g, 0).0, centre_px(&g, 0).1);
    let blue_end = render::colour_at(Scale::Diverging, 0.0);
    assert_eq!(neg2, blue_end);
}

#[test]
fn named_rectangles_are_outlined_not_filled() {
    let mut layout = Layout::square(2.0);
    layout.named.push(NamedRect {
        name: "fragment".into(),
        rect: Rect {
            u0: 2.0,
            v0: 2.0,
            u1: 6.0,
            v1: 4.0,
        },
    });
    let g = Grid::new(&frame(8.0, 6.0), &layout).unwrap();
    assert_eq!(g.fields.len(), g.n_cells + 1);
    let c = comparison(&g, |i| (FieldStatus::Ok, i as f64 * 1e-4, false));
    let png_bytes = render::change_n_raster(&g, &c, "named").unwrap();
    keep("raster_named.png", &png_bytes);
    let img = decode(&png_bytes);
    let lay = raster_layout(&g);
    // Middle of the named rectangle's bottom edge: the outline, an orange not on viridis.
    let (x, y) = lay.pixel(4.0, 2.0);
    let p = img.px(x.round() as i32, y.round() as i32);
    assert!(p[0] > 200 && p[1] < 140 && p[2] < 60, "outline {p:?}");
    let (_, d) = viridis_position(p);
    assert!(d > 60, "outline colour {p:?} is too close to the map");
    // The grid cell under the middle of the named rectangle keeps its own colour.
    // Row 1, column 1 of the 4-column grid: (2..4, 2..4) m.
    let cols = g.cols();
    let (x, y) = centre_px(&g, cols + 1);
    let (_, d) = viridis_position(img.px(x, y));
    assert!(d <= 6);
}

#[test]
fn ten_thousand_fields_render() {
    // 200 m × 50 m with 1 m fields: 10 000 cells, values a smooth bulge.
    let g = grid(200.0, 50.0, 1.0, 1.0);
    assert_eq!(g.n_cells, 10_000);
    let c = comparison(&g, |i| {
        let (r, col) = ((i / 200) as f64, (i % 200) as f64);
        let v = 0.01 * (-((col - 100.0) / 40.0).powi(2) - ((r - 25.0) / 15.0).powi(2)).exp();
        let status = if i % 97 == 0 {
            FieldStatus::NoData
        } else {
            FieldStatus::Ok
        };
        (status, v, v > 0.008)
    });
    let t = std::time::Instant::now();
    let png_bytes = render::change_n_raster(&g, &c, "10 000 fields").unwrap();
    println!(
        "10 000-field raster: {:?}, {} bytes",
        t.elapsed(),
        png_bytes.len()
    );
    keep("raster_10000.png", &png_bytes);
    let img = decode(&png_bytes);
    assert_eq!(img.w, raster_layout(&g).width);
}

#[test]
fn fonts_register_once_from_many_threads() {
    let handles: Vec<_> = (0..4)
        .map(|k| {
            std::thread::spawn(move || {
                render::register_fonts().unwrap();
                let g = grid(4.0, 2.0, 1.0, 1.0);
                let c = comparison(&g, |i| (FieldStatus::Ok, (i + k) as f64 * 1e-3, false));
                decode(&render::change_n_raster(&g, &c, "threads").unwrap()).w
            })
        })
        .collect();
    for h in handles {
        assert!(h.join().unwrap() > 0);
    }
}

fn day(n: i64) -> DateTime<Utc> {
    Utc.with_ymd_and_hms(2023, 3, 1, 10, 0, 0).unwrap() + Duration::days(n)
}

fn series(field: &str, slope_per_year: f64, offset: f64) -> PlotSeries {
    // Quarterly epochs over two years; value = offset + slope·t + a small wiggle.
    let points: Vec<_> = (0..9)
        .map(|k| {
            let t = day(k * 91);
            let yrs = (k * 91) as f64 / 365.25;
            let wiggle = 0.0004 * ((k as f64) * 2.1).sin();
            (t, offset + slope_per_year * yrs + wiggle)
        })
        .collect();
    PlotSeries {
        field: field.into(),
        points,
        sen: Some(SenLine {
            t0: day(4 * 91),
            value_at_t0: offset + slope_per_year * (4.0 * 91.0 / 365.25),
            slope_per_year,
            ci_per_year: [slope_per_year * 0.6, slope_per_year * 1.4],
        }),
    }
}

#[test]
fn trend_plot_draws_series_in_the_plot_area() {
    let s = vec![
        series("004_012", 0.0015, 0.001),
        series("004_013", 0.0008, 0.0015),
        PlotSeries {
            field: "fragment".into(),
            points: (0..9).map(|k| (day(k * 91 + 5), 0.002)).collect(),
            sen: None,
        },
    ];
    let png_bytes = render::trend_plot(&s, "change N, worst fields", "change N [m]").unwrap();
    keep("trend.png", &png_bytes);
    let img = decode(&png_bytes);
    assert!(img.w >= 800 && img.h >= 500, "{} × {}", img.w, img.h);
    // The plot area is the left part below the title; away from the axes, count pixels that
    // are not the white background or the light grey mesh lines (channels equal and ≥ 200).
    let mut ink = 0;
    for y in (img.h as i32 / 5)..(img.h as i32 * 4 / 5) {
        for x in (img.w as i32 / 6)..(img.w as i32 * 3 / 5) {
            let p = img.px(x, y);
            let background = p[0] == p[1] && p[1] == p[2] && p[0] >= 200;
            if !background {
                ink += 1;
            }
        }
    }
    // Three series of 9 markers (≈ 80 px each), lines and two bands: well over a thousand
    // pixels; an empty plot would have none.
    assert!(ink > 1000, "only {ink} drawn pixels in the plot area");
}

#[test]
fn trend_plot_survives_odd_input() {
    let unit = "offset [mm]";
    for s in [
        vec![],
        vec![PlotSeries {
            field: "a".into(),
            points: vec![],
            sen: None,
        }],
        vec![PlotSeries {
            field: "nan".into(),
            points: vec![(day(0), f64::NAN), (day(10), f64::INFINITY)],
            sen: Some(SenLine {
                t0: day(0),
                value_at_t0: f64::NAN,
                slope_per_year: 1.0,
                ci_per_year: [f64::NAN, f64::INFINITY],
            }),
        }],
        vec![PlotSeries {
            field: "one".into(),
            points: vec![(day(0), 3.0)],
            sen: None,
        }],
        vec![PlotSeries {
            field: "line only".into(),
            points: vec![],
            sen: Some(SenLine {
                t0: day(0),
                value_at_t0: 1.0,
                slope_per_year: 2.0,
                ci_per_year: [-1e9, 1e9],
            }),
        }],
        vec![PlotSeries {
            field: "same time".into(),
            points: vec![(day(0), 1.0), (day(0), 1.0), (day(0), 1.0)],
            sen: None,
        }],
        vec![PlotSeries {
            field: "unsorted, huge".into(),
            points: vec![(day(30), 1e300), (day(0), -1e300), (day(10), 0.0)],
            sen: None,
        }],
        (0..40)
            .map(|k| series(&format!("f{k}"), 1e-3 * k as f64, 0.0))
            .collect(),
    ] {
        let png_bytes = render::trend_plot(&s, "odd", unit).unwrap();
        let img = decode(&png_bytes);
        assert!(img.w > 0 && img.h > 0);
    }
}
