//! Line plots with a ±1 std band (Fig. 4 and 5), drawn by plotters into a pixel buffer and
//! written as PNG atomically. Text uses the DejaVu Sans font shipped in `assets/` (its licence
//! beside it), so no system font library is needed.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Result};
use plotters::prelude::*;

/// One curve of a figure: at each x (an episode), the mean and std over seeds.
pub struct Curve {
    pub label: String,
    pub x: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

const SIZE: (u32, u32) = (960, 560);
/// Line colours (matplotlib's tab10), distinct on white.
const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn register_font() -> Result<()> {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
            .map_err(|_| "the font in assets/DejaVuSans.ttf does not load".to_string())
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// Draws `curves` (x = episode) with their ±1 std bands into a PNG at `path`; `y_desc` names
/// the y axis.
pub fn curves(path: &Path, title: &str, y_desc: &str, curves: &[Curve]) -> Result<()> {
    register_font()?;
    let e = |err: String| anyhow!("cannot draw {}: {err}", path.display());
    let mut buf = vec![255u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, SIZE).into_drawing_area();
        let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
        for &x in curves.iter().flat_map(|c| &c.x) {
            (x0, x1) = (x0.min(x), x1.max(x));
        }
        if !(x0.is_finite() && x1 > x0) {
            (x0, x1) = (0.0, x0.max(0.0) + 1.0);
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for c in curves {
            for (m, s) in c.mean.iter().zip(&c.std) {
                lo = lo.min(m - s);
                hi = hi.max(m + s);
            }
        }
        if !lo.is_finite() || !hi.is_finite() {
            (lo, hi) = (-10.0, 10.0);
        }
        let pad = ((hi - lo) * 0.08).max(0.5);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, (lo - pad)..(hi + pad))
            .map_err(|x| e(x.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("episode")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_desc(y_desc)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|x| e(x.to_string()))?;
        for (i, c) in curves.iter().enumerate() {
            let color = COLORS[i % COLORS.len()].to_rgba();
            let points = |f: fn(f64, f64) -> f64| -> Vec<(f64, f64)> {
                c.x.iter()
                    .zip(c.mean.iter().zip(&c.std))
                    .map(|(&x, (&m, &s))| (x, f(m, s)))
                    .collect()
            };
            let mut band = points(|m, s| m + s);
            let mut low = points(|m, s| m - s);
            low.reverse();
            band.extend(low);
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band,
                    color.mix(0.18).filled(),
                )))
                .map_err(|x| e(x.to_string()))?;
            let line = points(|m, _| m);
            chart
                .draw_series(LineSeries::new(line, color.stroke_width(2)))
                .map_err(|x| e(x.to_string()))?
                .label(c.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(|x| e(x.to_string()))?;
        root.present().map_err(|x| e(x.to_string()))?;
    }
    let img = image::RgbImage::from_raw(SIZE.0, SIZE.1, buf)
        .ok_or_else(|| anyhow!("plot buffer has the wrong size"))?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|x| e(x.to_string()))?;
    crate::checkpoint::write_atomic(path, &png)
}
