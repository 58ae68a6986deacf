//! Pictures: top-down maps with paths, and egocentric frames with a path drawn on the floor.

use image::{Rgb, RgbImage};
use nalgebra::Point3;

use crate::episode::EpisodeResult;
use crate::geometry::{Pose2, V2, V3};
use crate::render::{CameraRig, Frame};
use crate::world::World;

/// Colours of the pictures.
pub mod palette {
    /// Driven path.
    pub const DRIVEN: [u8; 3] = [30, 90, 220];
    /// Predicted or planned paths.
    pub const PREDICTED: [u8; 3] = [245, 140, 20];
    /// The target's outline.
    pub const TARGET: [u8; 3] = [20, 200, 60];
    /// The start pose.
    pub const START: [u8; 3] = [200, 30, 200];
}

/// Draws a line of `width_px`.
pub fn line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), colour: [u8; 3], width_px: f32) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f32 / n as f32;
        disc(
            img,
            (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t),
            width_px / 2.0,
            colour,
        );
    }
}

/// Draws a filled disc.
pub fn disc(img: &mut RgbImage, c: (f32, f32), r: f32, colour: [u8; 3]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let ri = r.ceil() as i64;
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let (x, y) = (c.0.round() as i64 + dx, c.1.round() as i64 + dy);
            if ((dx * dx + dy * dy) as f32) <= r * r + 0.25 && x >= 0 && y >= 0 && x < w && y < h {
                img.put_pixel(x as u32, y as u32, Rgb(colour));
            }
        }
    }
}

/// Fills a polygon (even-odd rule at pixel centres).
pub fn fill_polygon(img: &mut RgbImage, poly: &[(f32, f32)], colour: [u8; 3]) {
    if poly.len() < 3 {
        return;
    }
    let (lo, hi) = poly
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), p| {
            (l.min(p.1), h.max(p.1))
        });
    let (y0, y1) = (
        lo.floor().max(0.0) as u32,
        hi.ceil().min(img.height() as f32) as u32,
    );
    for y in y0..y1 {
        let yc = y as f32 + 0.5;
        let mut xs: Vec<f32> = Vec::new();
        for k in 0..poly.len() {
            let (p, q) = (poly[k], poly[(k + 1) % poly.len()]);
            if (p.1 <= yc) != (q.1 <= yc) {
                xs.push(p.0 + (yc - p.1) * (q.0 - p.0) / (q.1 - p.1));
            }
        }
        xs.sort_by(f32::total_cmp);
        for pair in xs.chunks(2) {
            if let [a, b] = pair {
                let (a, b) = (
                    (a - 0.5).ceil().max(0.0) as u32,
                    ((b - 0.5).ceil().min(img.width() as f32)) as u32,
                );
                for x in a..b {
                    img.put_pixel(x, y, Rgb(colour));
                }
            }
        }
    }
}

/// A top-down map of a world at a fixed scale.
pub struct TopDown {
    /// The picture.
    pub image: RgbImage,
    origin: V2,
    px_per_m: f32,
    height: u32,
}

impl TopDown {
    /// The map of `world` (walls, object footprints in their colours), `px_per_m` pixels
    /// per metre; north is up.
    pub fn new(world: &World, px_per_m: f32) -> Self {
        let margin = 0.5;
        let origin = world.min_m - V2::new(margin, margin);
        let size = world.max_m - world.min_m + V2::new(2.0 * margin, 2.0 * margin);
        let (w, h) = (
            (size.x * px_per_m).ceil() as u32,
            (size.y * px_per_m).ceil() as u32,
        );
        let floor = world.floor.albedo.map(|c| (180.0 + 60.0 * c) as u8);
        let mut map = Self {
            image: RgbImage::from_pixel(w, h, Rgb([250, 250, 250])),
            origin,
            px_per_m,
            height: h,
        };
        let corners = [
            world.min_m,
            V2::new(world.max_m.x, world.min_m.y),
            world.max_m,
            V2::new(world.min_m.x, world.max_m.y),
        ];
        let area: Vec<(f32, f32)> = corners.iter().map(|p| map.px(*p)).collect();
        fill_polygon(&mut map.image, &area, floor);
        for wall in &world.walls {
            let poly: Vec<(f32, f32)> = wall.footprint.iter().map(|p| map.px(*p)).collect();
            fill_polygon(&mut map.image, &poly, [70, 70, 75]);
        }
        for o in &world.objects {
            let poly: Vec<(f32, f32)> = o.footprint().iter().map(|p| map.px(*p)).collect();
            fill_polygon(
                &mut map.image,
                &poly,
                o.colour.rgb().map(|c| (c * 255.0) as u8),
            );
            map.outline(&o.footprint(), [20, 20, 20], 1.0);
        }
        map
    }

    /// Pixel of a world point.
    pub fn px(&self, p: V2) -> (f32, f32) {
        (
            (p.x - self.origin.x) * self.px_per_m,
            self.height as f32 - (p.y - self.origin.y) * self.px_per_m,
        )
    }

    /// Draws a closed outline.
    pub fn outline(&mut self, poly: &[V2], colour: [u8; 3], width_px: f32) {
        for k in 0..poly.len() {
            let (a, b) = (self.px(poly[k]), self.px(poly[(k + 1) % poly.len()]));
            line(&mut self.image, a, b, colour, width_px);
        }
    }

    /// Draws an open path.
    pub fn path(&mut self, points: &[V2], colour: [u8; 3], width_px: f32) {
        for pair in points.windows(2) {
            let (a, b) = (self.px(pair[0]), self.px(pair[1]));
            line(&mut self.image, a, b, colour, width_px);
        }
    }

    /// Draws a pose as a disc of the body radius with a heading tick.
    pub fn pose(&mut self, pose: &Pose2, radius_m: f32, colour: [u8; 3]) {
        let c = self.px(pose.position());
        disc(&mut self.image, c, radius_m * self.px_per_m, colour);
        let tip = self.px(pose.to_world(V2::new(radius_m * 2.0, 0.0)));
        line(&mut self.image, c, tip, colour, 2.0);
    }
}

/// The top-down picture of an episode: the world at its end, the target outlined, the driven
/// path, the predicted paths and the start pose.
pub fn episode_map(result: &EpisodeResult, radius_m: f32, px_per_m: f32) -> RgbImage {
    let world = result.spec.world();
    let mut map = TopDown::new(&world, px_per_m);
    let target: Vec<V2> = result
        .target_footprint
        .iter()
        .map(|p| V2::from(*p))
        .collect();
    map.outline(&target, palette::TARGET, 3.0);
    for (_, path) in &result.predicted {
        let pts: Vec<V2> = path.iter().map(|p| V2::from(*p)).collect();
        map.path(&pts, palette::PREDICTED, 1.5);
    }
    let driven: Vec<V2> = result.trajectory.iter().map(|p| p.position()).collect();
    map.path(&driven, palette::DRIVEN, 2.5);
    map.pose(&result.spec.start, radius_m, palette::START);
    if let Some(end) = result.trajectory.last() {
        map.pose(end, radius_m, palette::DRIVEN);
    }
    map.image
}

/// The frame as an image with a robot-frame floor path (`x` forward, `y` left, metres) drawn
/// on it, as the rig carried at the origin sees the floor.
pub fn frame_with_path(frame: &Frame, rig: &CameraRig, path: &[V2], colour: [u8; 3]) -> RgbImage {
    let small = frame.rgb_image();
    // Small frames (a 96-pixel policy camera) are enlarged so a person can see them.
    let k = (256 / frame.width.max(1)).clamp(1, 4) as u32;
    let mut img = image::imageops::resize(
        &small,
        small.width() * k,
        small.height() * k,
        image::imageops::FilterType::Nearest,
    );
    let k = k as f32;
    let origin = Pose2::default();
    let r = rig.rotation(&origin).transpose();
    let c = rig.position(&origin);
    let project = |p: &V2| {
        let q = r * (V3::new(p.x, p.y, 0.0) - c);
        rig.model()
            .project(&Point3::new(q.x as f64, q.y as f64, q.z as f64))
            .map(|px| (px.x as f32 * k, px.y as f32 * k))
    };
    let width = (img.width() as f32 / 80.0).max(1.5);
    let mut prev = None;
    for p in std::iter::once(V2::zeros()).chain(path.iter().copied()) {
        let now = project(&p);
        if let (Some(a), Some(b)) = (prev, now) {
            line(&mut img, a, b, colour, width);
        }
        if let (Some(b), false) = (now, p == V2::zeros()) {
            disc(&mut img, b, width, colour);
        }
        prev = now;
    }
    img
}

/// 5×7 glyphs (rows top to bottom, bit 4 = left column) for the characters pictures label
/// things with; lower case is drawn as upper case, anything else as a blank.
fn glyph(c: char) -> [u8; 7] {
    let rows: [&str; 7] = match c.to_ascii_uppercase() {
        'A' => [
            "01110", "10001", "10001", "11111", "10001", "10001", "10001",
        ],
        'B' => [
            "11110", "10001", "10001", "11110", "10001", "10001", "11110",
        ],
        'C' => [
            "01110", "10001", "10000", "10000", "10000", "10001", "01110",
        ],
        'D' => [
            "11110", "10001", "10001", "10001", "10001", "10001", "11110",
        ],
        'E' => [
            "11111", "10000", "10000", "11110", "10000", "10000", "11111",
        ],
        'F' => [
            "11111", "10000", "10000", "11110", "10000", "10000", "10000",
        ],
        'G' => [
            "01110", "10001", "10000", "10111", "10001", "10001", "01111",
        ],
        'H' => [
            "10001", "10001", "10001", "11111", "10001", "10001", "10001",
        ],
        'I' => [
            "01110", "00100", "00100", "00100", "00100", "00100", "01110",
        ],
        'J' => [
            "00111", "00010", "00010", "00010", "00010", "10010", "01100",
        ],
        'K' => [
            "10001", "10010", "10100", "11000", "10100", "10010", "10001",
        ],
        'L' => [
            "10000", "10000", "10000", "10000", "10000", "10000", "11111",
        ],
        'M' => [
            "10001", "11011", "10101", "10101", "10001", "10001", "10001",
        ],
        'N' => [
            "10001", "10001", "11001", "10101", "10011", "10001", "10001",
        ],
        'O' => [
            "01110", "10001", "10001", "10001", "10001", "10001", "01110",
        ],
        'P' => [
            "11110", "10001", "10001", "11110", "10000", "10000", "10000",
        ],
        'Q' => [
            "01110", "10001", "10001", "10001", "10101", "10010", "01101",
        ],
        'R' => [
            "11110", "10001", "10001", "11110", "10100", "10010", "10001",
        ],
        'S' => [
            "01111", "10000", "10000", "01110", "00001", "00001", "11110",
        ],
        'T' => [
            "11111", "00100", "00100", "00100", "00100", "00100", "00100",
        ],
        'U' => [
            "10001", "10001", "10001", "10001", "10001", "10001", "01110",
        ],
        'V' => [
            "10001", "10001", "10001", "10001", "10001", "01010", "00100",
        ],
        'W' => [
            "10001", "10001", "10001", "10101", "10101", "10101", "01010",
        ],
        'X' => [
            "10001", "10001", "01010", "00100", "01010", "10001", "10001",
        ],
        'Y' => [
            "10001", "10001", "01010", "00100", "00100", "00100", "00100",
        ],
        'Z' => [
            "11111", "00001", "00010", "00100", "01000", "10000", "11111",
        ],
        '0' => [
            "01110", "10001", "10011", "10101", "11001", "10001", "01110",
        ],
        '1' => [
            "00100", "01100", "00100", "00100", "00100", "00100", "01110",
        ],
        '2' => [
            "01110", "10001", "00001", "00010", "00100", "01000", "11111",
        ],
        '3' => [
            "11111", "00010", "00100", "00010", "00001", "10001", "01110",
        ],
        '4' => [
            "00010", "00110", "01010", "10010", "11111", "00010", "00010",
        ],
        '5' => [
            "11111", "10000", "11110", "00001", "00001", "10001", "01110",
        ],
        '6' => [
            "00110", "01000", "10000", "11110", "10001", "10001", "01110",
        ],
        '7' => [
            "11111", "00001", "00010", "00100", "01000", "01000", "01000",
        ],
        '8' => [
            "01110", "10001", "10001", "01110", "10001", "10001", "01110",
        ],
        '9' => [
            "01110", "10001", "10001", "01111", "00001", "00010", "01100",
        ],
        '.' => [
            "00000", "00000", "00000", "00000", "00000", "01100", "01100",
        ],
        ',' => [
            "00000", "00000", "00000", "00000", "01100", "00100", "01000",
        ],
        '-' => [
            "00000", "00000", "00000", "11111", "00000", "00000", "00000",
        ],
        '_' => [
            "00000", "00000", "00000", "00000", "00000", "00000", "11111",
        ],
        ':' => [
            "00000", "01100", "01100", "00000", "01100", "01100", "00000",
        ],
        '/' => [
            "00001", "00010", "00010", "00100", "01000", "01000", "10000",
        ],
        '(' => [
            "00010", "00100", "01000", "01000", "01000", "00100", "00010",
        ],
        ')' => [
            "01000", "00100", "00010", "00010", "00010", "00100", "01000",
        ],
        '%' => [
            "11000", "11001", "00010", "00100", "01000", "10011", "00011",
        ],
        '=' => [
            "00000", "00000", "11111", "00000", "11111", "00000", "00000",
        ],
        '+' => [
            "00000", "00100", "00100", "11111", "00100", "00100", "00000",
        ],
        _ => ["00000"; 7],
    };
    rows.map(|r| u8::from_str_radix(r, 2).unwrap_or(0))
}

/// Width of `text` drawn at `scale`, pixels.
pub fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * 6 * scale
}

/// Draws `text` with its top-left corner at `(x, y)`, each glyph pixel `scale` pixels wide.
pub fn text(img: &mut RgbImage, x: i64, y: i64, text: &str, colour: [u8; 3], scale: u32) {
    let s = scale.max(1) as i64;
    for (k, c) in text.chars().enumerate() {
        let rows = glyph(c);
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (1 << (4 - col)) == 0 {
                    continue;
                }
                for dy in 0..s {
                    for dx in 0..s {
                        let (px, py) = (x + (k as i64 * 6 + col) * s + dx, y + r as i64 * s + dy);
                        if px >= 0
                            && py >= 0
                            && (px as u32) < img.width()
                            && (py as u32) < img.height()
                        {
                            img.put_pixel(px as u32, py as u32, Rgb(colour));
                        }
                    }
                }
            }
        }
    }
}
