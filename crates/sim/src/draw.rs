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

/// Draws a line of `width_px` with round ends: a filled quad along it and a disc at each end
/// (imageproc's lines are one pixel wide).
pub fn line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), colour: [u8; 3], width_px: f32) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let length = dx.hypot(dy);
    let half = width_px / 2.0;
    if length > 0.0 && half > 0.5 {
        let (nx, ny) = (-dy / length * half, dx / length * half);
        let quad = [
            (a.0 + nx, a.1 + ny),
            (b.0 + nx, b.1 + ny),
            (b.0 - nx, b.1 - ny),
            (a.0 - nx, a.1 - ny),
        ];
        fill_polygon(img, &quad, colour);
    } else if length > 0.0 {
        imageproc::drawing::draw_line_segment_mut(img, a, b, Rgb(colour));
    }
    disc(img, a, half, colour);
    disc(img, b, half, colour);
}

/// Draws a filled disc of radius `r` pixels (rounded to whole pixels).
pub fn disc(img: &mut RgbImage, c: (f32, f32), r: f32, colour: [u8; 3]) {
    let (x, y) = (c.0.round(), c.1.round());
    // Far outside the picture (a path point projected near the horizon) nothing is drawn;
    // the bound also keeps the casts to i32 exact.
    let reach = r.abs() + 1.0;
    if !(x > -reach
        && y > -reach
        && x < img.width() as f32 + reach
        && y < img.height() as f32 + reach)
    {
        return;
    }
    imageproc::drawing::draw_filled_circle_mut(
        img,
        (x as i32, y as i32),
        r.round() as i32,
        Rgb(colour),
    );
}

/// Fills a polygon (its corners rounded to whole pixels); fewer than three corners draw
/// nothing.
pub fn fill_polygon(img: &mut RgbImage, poly: &[(f32, f32)], colour: [u8; 3]) {
    if poly.len() < 3 || poly.iter().any(|p| !p.0.is_finite() || !p.1.is_finite()) {
        return;
    }
    // Corners far outside are clamped so the integer corners stay representable.
    let limit = 4.0 * (img.width().max(img.height()) as f32 + 16.0);
    let mut corners: Vec<imageproc::point::Point<i32>> = poly
        .iter()
        .map(|p| {
            imageproc::point::Point::new(
                p.0.clamp(-limit, limit).round() as i32,
                p.1.clamp(-limit, limit).round() as i32,
            )
        })
        .collect();
    // imageproc closes the outline itself and rejects a closing corner equal to the first.
    corners.dedup();
    while corners.len() > 1 && corners.first() == corners.last() {
        corners.pop();
    }
    if corners.len() < 2 {
        return;
    }
    imageproc::drawing::draw_polygon_mut(img, &corners, Rgb(colour));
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

#[cfg(test)]
mod tests {
    use super::*;

    fn painted(img: &RgbImage, colour: [u8; 3]) -> usize {
        img.pixels().filter(|p| p.0 == colour).count()
    }

    #[test]
    fn a_square_fills_its_pixels_boundary_included() {
        let mut img = RgbImage::new(40, 40);
        let square = [(5.0, 5.0), (15.0, 5.0), (15.0, 15.0), (5.0, 15.0)];
        fill_polygon(&mut img, &square, [9, 9, 9]);
        // Integer corners 5..=15 on both axes: 11 × 11 pixels.
        assert_eq!(painted(&img, [9, 9, 9]), 121);
        assert_eq!(img.get_pixel(4, 10).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(16, 10).0, [0, 0, 0]);
    }

    #[test]
    fn a_thick_line_covers_its_band_and_nothing_beyond() {
        let mut img = RgbImage::new(40, 40);
        line(&mut img, (10.0, 20.0), (30.0, 20.0), [1, 2, 3], 4.0);
        for x in 10..=30 {
            for y in 18..=22 {
                assert_eq!(
                    img.get_pixel(x, y).0,
                    [1, 2, 3],
                    "({x}, {y}) inside the band"
                );
            }
            assert_eq!(img.get_pixel(x, 24).0, [0, 0, 0], "({x}, 24) outside it");
        }
        // The round ends reach half the width past each end point, no further.
        assert_eq!(img.get_pixel(8, 20).0, [1, 2, 3]);
        assert_eq!(img.get_pixel(7, 20).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(32, 20).0, [1, 2, 3]);
        assert_eq!(img.get_pixel(33, 20).0, [0, 0, 0]);
    }

    #[test]
    fn shapes_outside_or_not_finite_draw_nothing() {
        let mut img = RgbImage::new(20, 20);
        disc(&mut img, (1e9, -1e9), 3.0, [5, 5, 5]);
        line(&mut img, (f32::NAN, 0.0), (1e12, 1e12), [5, 5, 5], 2.0);
        fill_polygon(
            &mut img,
            &[(0.0, 0.0), (f32::INFINITY, 0.0), (5.0, 5.0)],
            [5, 5, 5],
        );
        fill_polygon(&mut img, &[(1.0, 1.0), (1.0, 1.0), (1.0, 1.0)], [5, 5, 5]);
        fill_polygon(
            &mut img,
            &[(-1e30, -1e30), (1e30, -1e30), (1e30, 1e30)],
            [7, 7, 7],
        );
        assert_eq!(painted(&img, [5, 5, 5]), 0);
        // A triangle far larger than the picture covers the half below its diagonal.
        assert!(painted(&img, [7, 7, 7]) >= 200);
    }
}
