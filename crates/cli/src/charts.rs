//! Charts the binary writes as PNG: training curves and bar charts, with axes, ticks and
//! legends, through plotters into an RGB buffer. Text uses DejaVu Sans, shipped in
//! `crates/cli/assets` (its licence beside it), so nothing depends on the fonts a machine has.

use std::path::Path;
use std::sync::Once;

use anyhow::Context;
use image::RgbImage;
use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};

/// The family every chart names; registered once from the shipped font.
const FONT: &str = "sans-serif";

fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The shipped file is a valid TrueType font; a failure would show as missing text.
        let bytes: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        let _ = register_font(FONT, FontStyle::Normal, bytes);
    });
}

/// Draws into a `width × height` white RGB image with `draw`.
fn render(
    width: u32,
    height: u32,
    draw: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<RgbImage> {
    register_fonts();
    let mut buffer = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (width, height)).into_drawing_area();
        draw(root)?;
    }
    RgbImage::from_raw(width, height, buffer).context("chart buffer of the wrong size")
}

fn plot_error(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing a chart: {e}")
}

/// Training (blue) and validation (red) J_pose against the step, 720×420.
pub fn loss_curves(train: &[(usize, f64)], val: &[(usize, f64)]) -> anyhow::Result<RgbImage> {
    let finite = |s: &[(usize, f64)]| -> Vec<(f64, f64)> {
        s.iter()
            .filter(|p| p.1.is_finite())
            .map(|&(x, y)| (x as f64, y))
            .collect()
    };
    let (train, val) = (finite(train), finite(val));
    let last = train.iter().chain(&val).map(|p| p.0).fold(1.0, f64::max);
    let top = train.iter().chain(&val).map(|p| p.1).fold(1e-9, f64::max) * 1.05;
    render(720, 420, |root| {
        root.fill(&WHITE).map_err(plot_error)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("J_pose per step", (FONT, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..last, 0.0..top)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("J_pose")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .label_style((FONT, 13))
            .draw()
            .map_err(plot_error)?;
        for (points, colour, name) in [(train, BLUE, "training"), (val, RED, "validation")] {
            chart
                .draw_series(LineSeries::new(points, colour.stroke_width(1)))
                .map_err(plot_error)?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        chart
            .configure_series_labels()
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?;
        root.present().map_err(plot_error)
    })
}

/// The end point's bearing against the target's, one dot per `(target, end)` pair (radians,
/// + = right), with the diagonal a policy that follows bearings in full would lie on; 480×480.
pub fn bearing_scatter(pairs: &[(f64, f64)], step: usize) -> anyhow::Result<RgbImage> {
    let points: Vec<(f64, f64)> = pairs
        .iter()
        .copied()
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let span = points
        .iter()
        .map(|p| p.0.abs().max(p.1.abs()))
        .fold(0.5f64, f64::max)
        .min(std::f64::consts::PI)
        * 1.05;
    render(480, 480, |root| {
        root.fill(&WHITE).map_err(plot_error)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("bearing of the end point, step {step}"), (FONT, 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(-span..span, -span..span)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc("target bearing (rad, + right)")
            .y_desc("end point bearing (rad)")
            .label_style((FONT, 13))
            .draw()
            .map_err(plot_error)?;
        chart
            .draw_series(LineSeries::new(
                vec![(-span, -span), (span, span)],
                BLACK.mix(0.5).stroke_width(1),
            ))
            .map_err(plot_error)?;
        chart
            .draw_series(
                points
                    .iter()
                    .map(|&p| Circle::new(p, 2, BLUE.mix(0.5).filled())),
            )
            .map_err(plot_error)?;
        root.present().map_err(plot_error)
    })
}

/// A horizontal bar chart, one bar per `(label, value)`, the first at the top, each with its
/// value at its end; 720 wide, 24 pixels a bar.
pub fn bar_chart(title: &str, bars: &[(String, f64)]) -> anyhow::Result<RgbImage> {
    let n = bars.len().max(1);
    let max = bars.iter().map(|b| b.1).fold(1e-12, f64::max);
    // Rows from the bottom: row i holds bar n−1−i, so the first bar is the top one.
    let label = |row: usize| bars.get(n - 1 - row).map(|b| b.0.clone());
    render(720, 70 + 24 * n as u32, |root| {
        root.fill(&WHITE).map_err(plot_error)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 18))
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(160)
            .build_cartesian_2d(0.0..max * 1.15, (0..n).into_segmented())
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(n)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|v| match v {
                SegmentValue::CenterOf(row) => label(*row).unwrap_or_default(),
                _ => String::new(),
            })
            .label_style((FONT, 13))
            .draw()
            .map_err(plot_error)?;
        chart
            .draw_series(
                Histogram::horizontal(&chart)
                    .style(RGBColor(60, 110, 200).filled())
                    .margin(3)
                    .data(bars.iter().enumerate().map(|(i, b)| (n - 1 - i, b.1))),
            )
            .map_err(plot_error)?;
        chart
            .draw_series(bars.iter().enumerate().map(|(i, (_, v))| {
                let text = if v.fract() == 0.0 {
                    format!(" {v:.0}")
                } else {
                    format!(" {v:.2}")
                };
                Text::new(
                    text,
                    (*v, SegmentValue::CenterOf(n - 1 - i)),
                    TextStyle::from((FONT, 13).into_font()).pos(Pos::new(HPos::Left, VPos::Center)),
                )
            }))
            .map_err(plot_error)?;
        root.present().map_err(plot_error)
    })
}

/// Writes `image` to `path` as PNG.
pub fn save(image: &RgbImage, path: &Path) -> anyhow::Result<()> {
    image
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels of the bars' blue in row `y`.
    fn blue_run(img: &RgbImage, y: u32) -> u32 {
        (0..img.width())
            .filter(|&x| img.get_pixel(x, y).0 == [60, 110, 200])
            .count() as u32
    }

    #[test]
    fn bars_are_as_long_as_their_values_say() {
        // 40 against 20 against 10: the bars' lengths halve, to within a pixel of the scale.
        let bars = vec![
            ("chair".to_string(), 40.0),
            ("table".to_string(), 20.0),
            ("lamp".to_string(), 10.0),
        ];
        let img = bar_chart("objects per noun", &bars).expect("draws");
        assert_eq!((img.width(), img.height()), (720, 70 + 24 * 3));
        let mut lengths: Vec<u32> = (0..img.height())
            .map(|y| blue_run(&img, y))
            .filter(|&l| l > 0)
            .collect();
        lengths.dedup();
        assert_eq!(lengths.len(), 3, "three bars, each one length: {lengths:?}");
        let (a, b, c) = (lengths[0] as f64, lengths[1] as f64, lengths[2] as f64);
        assert!(
            (a / b - 2.0).abs() < 2.0 / b && (b / c - 2.0).abs() < 2.0 / c,
            "{lengths:?}"
        );
        // Text is drawn (labels in near-black), not left out for want of a font.
        let dark = img.pixels().filter(|p| p.0.iter().all(|&v| v < 80)).count();
        assert!(dark > 200, "{dark} dark pixels");
    }

    #[test]
    fn loss_curves_draw_both_series_and_skip_non_finite_values() {
        let train: Vec<(usize, f64)> = (0..100).map(|s| (s, 2.0 / (1.0 + s as f64))).collect();
        let val = vec![(0, 2.0), (50, f64::NAN), (99, 0.1)];
        let img = loss_curves(&train, &val).expect("draws");
        // Line pixels are blended at their edges: count those of the series' hue.
        let count = |hue: fn(&[u8; 3]) -> bool| img.pixels().filter(|p| hue(&p.0)).count();
        let blue = count(|&[r, g, b]| b > 200 && r < 100 && g < 100);
        let red = count(|&[r, g, b]| r > 200 && g < 100 && b < 100);
        // The validation line runs corner to corner of the plot, about 640 pixels wide.
        assert!(blue > 300 && red > 300, "{blue} blue, {red} red pixels");
    }
}
