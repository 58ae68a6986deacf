//! Between ROS messages and what the runtime takes: camera images to RGB, the predicted path
//! to `nav_msgs/Path` in the robot's frame, scans and odometry to the safety guard's inputs.

use image::{ImageBuffer, Rgb, RgbImage};
use lelan_infer::{ImageRef, Odometry as GuardOdometry, PixelLayout};

use crate::Ros2Error;
use crate::msg::{
    CameraInfo, CompressedImage, Header, Image, LaserScan, Odometry, Path, Pose, PoseStamped,
};
use crate::msg::{Point, Quaternion};

/// The raw encodings the node reads, and their pixel layouts.
pub const RAW_ENCODINGS: [(&str, PixelLayout); 5] = [
    ("rgb8", PixelLayout::Rgb8),
    ("bgr8", PixelLayout::Bgr8),
    ("rgba8", PixelLayout::Rgba8),
    ("bgra8", PixelLayout::Bgra8),
    ("mono8", PixelLayout::Gray8),
];

/// A `sensor_msgs/Image` as an RGB picture. Rows may be padded (`step` ≥ width · bytes per
/// pixel). Any other encoding, or a buffer shorter than `height · step`, is an error naming
/// it.
pub fn image_to_rgb(image: &Image) -> Result<RgbImage, Ros2Error> {
    let Some(&(_, layout)) = RAW_ENCODINGS
        .iter()
        .find(|(name, _)| name.eq_ignore_ascii_case(&image.encoding))
    else {
        return Err(Ros2Error::Encoding {
            encoding: image.encoding.clone(),
            supported: RAW_ENCODINGS
                .iter()
                .map(|(n, _)| *n)
                .chain(["jpeg and png (CompressedImage)"])
                .collect::<Vec<_>>()
                .join(", "),
        });
    };
    let (w, h, step) = (
        image.width as usize,
        image.height as usize,
        image.step as usize,
    );
    let row = w
        .checked_mul(layout.bytes_per_pixel())
        .ok_or_else(|| bad_image(image, "width overflows"))?;
    if w == 0 || h == 0 {
        return Err(bad_image(image, "has no pixels"));
    }
    if step < row {
        return Err(bad_image(
            image,
            &format!("step {step} is shorter than a row of {row} bytes"),
        ));
    }
    let need = step
        .checked_mul(h - 1)
        .and_then(|n| n.checked_add(row))
        .ok_or_else(|| bad_image(image, "size overflows"))?;
    if image.data.len() < need {
        return Err(bad_image(
            image,
            &format!(
                "holds {} bytes, fewer than the {need} its size needs",
                image.data.len()
            ),
        ));
    }
    if step == row {
        let view = ImageRef::new(&image.data[..row * h], w, h, layout)?;
        return Ok(view.to_rgb());
    }
    let packed: Vec<u8> = (0..h)
        .flat_map(|y| &image.data[y * step..y * step + row])
        .copied()
        .collect();
    Ok(ImageRef::new(&packed, w, h, layout)?.to_rgb())
}

fn bad_image(image: &Image, why: &str) -> Ros2Error {
    Ros2Error::BadImage(format!(
        "{}×{} {} image {why}",
        image.width, image.height, image.encoding
    ))
}

/// A `sensor_msgs/CompressedImage` (JPEG or PNG, told by the file's own signature) as RGB.
pub fn compressed_to_rgb(image: &CompressedImage) -> Result<RgbImage, Ros2Error> {
    let format = image::guess_format(&image.data).map_err(|_| Ros2Error::Encoding {
        encoding: image.format.clone(),
        supported: "jpeg, png".into(),
    })?;
    if !matches!(format, image::ImageFormat::Jpeg | image::ImageFormat::Png) {
        return Err(Ros2Error::Encoding {
            encoding: format!("{} ({format:?} data)", image.format),
            supported: "jpeg, png".into(),
        });
    }
    // A header may not claim more pixels than the message's bytes can hold.
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(&image.data), format);
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(lelan_model::preprocess::decode_alloc_limit(
        image.data.len(),
    ));
    reader.limits(limits);
    let decoded = reader.decode().map_err(|e| {
        Ros2Error::BadImage(format!(
            "{} bytes of {:?} ({}): {e}",
            image.data.len(),
            format,
            image.format
        ))
    })?;
    Ok(decoded.to_rgb8())
}

/// An RGB picture as a `sensor_msgs/Image` in `rgb8`.
pub fn rgb_to_image(rgb: &ImageBuffer<Rgb<u8>, Vec<u8>>, header: Header) -> Image {
    Image {
        header,
        height: rgb.height(),
        width: rgb.width(),
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: rgb.width() * 3,
        data: rgb.as_raw().clone(),
    }
}

/// The predicted path (camera frame: `x` right, `z` forward, metres) as a `nav_msgs/Path` in
/// the robot's frame (REP 103: `x` forward, `y` left), each pose heading along the path.
pub fn path_message(x_right_m: &[f32], z_forward_m: &[f32], header: Header) -> Path {
    let points: Vec<(f64, f64)> = x_right_m
        .iter()
        .zip(z_forward_m)
        .map(|(&x, &z)| (z as f64, -x as f64))
        .collect();
    let mut previous = (0.0, 0.0);
    let poses = points
        .iter()
        .map(|&(x, y)| {
            let yaw = (y - previous.1).atan2(x - previous.0);
            previous = (x, y);
            PoseStamped {
                header: header.clone(),
                pose: Pose {
                    position: Point { x, y, z: 0.0 },
                    orientation: Quaternion::from_yaw(yaw),
                },
            }
        })
        .collect();
    Path { header, poses }
}

/// The scan's returns as points in the robot's frame (`x` forward, `y` left, metres), taking
/// the laser's frame as the robot's (mount the scanner at the base or pass its offset).
/// Returns outside `[range_min, range_max]` or not finite are dropped.
pub fn scan_points(scan: &LaserScan, laser_offset_m: (f64, f64)) -> Vec<[f64; 2]> {
    scan.ranges
        .iter()
        .enumerate()
        .filter(|(_, r)| r.is_finite() && **r >= scan.range_min && **r <= scan.range_max)
        .map(|(i, &r)| {
            let a = scan.angle_min as f64 + i as f64 * scan.angle_increment as f64;
            [
                laser_offset_m.0 + r as f64 * a.cos(),
                laser_offset_m.1 + r as f64 * a.sin(),
            ]
        })
        .filter(|p| p[0].is_finite() && p[1].is_finite())
        .collect()
}

/// Where a depth camera sits on the robot: looking straight ahead, level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthMount {
    /// Its position in the robot's frame, `(forward, left)` metres.
    pub offset_m: (f64, f64),
    /// Its height above the floor, metres.
    pub height_m: f64,
    /// Points this high above the floor or higher count (the floor itself does not), metres.
    pub min_height_m: f64,
    /// Points higher than this do not count (the body passes under them), metres.
    pub max_height_m: f64,
    /// Every this many pixels in each direction.
    pub stride_px: usize,
}

impl Default for DepthMount {
    fn default() -> Self {
        Self {
            offset_m: (0.0, 0.0),
            height_m: 0.5,
            min_height_m: 0.05,
            max_height_m: 1.0,
            stride_px: 4,
        }
    }
}

/// A depth image (millimetres, 0 = no return) as obstacle points in the robot's frame (`x`
/// forward, `y` left, metres), through the pinhole intrinsics of `info` (`fx, fy, cx, cy` of
/// `k`; distortion is ignored): the points between the mount's height limits. An image whose
/// size differs from `info`'s, or intrinsics that are not finite and positive, is an error.
pub fn depth_points(
    depth_mm: &image::ImageBuffer<image::Luma<u16>, Vec<u16>>,
    info: &CameraInfo,
    mount: &DepthMount,
) -> Result<Vec<[f64; 2]>, Ros2Error> {
    let (w, h) = depth_mm.dimensions();
    if (w, h) != (info.width, info.height) {
        return Err(Ros2Error::BadImage(format!(
            "depth image is {w}×{h}, its camera info {}×{}",
            info.width, info.height
        )));
    }
    let (fx, fy, cx, cy) = (info.k[0], info.k[4], info.k[2], info.k[5]);
    if !(fx.is_finite()
        && fy.is_finite()
        && fx > 0.0
        && fy > 0.0
        && cx.is_finite()
        && cy.is_finite())
    {
        return Err(Ros2Error::BadImage(format!(
            "camera info intrinsics fx {fx}, fy {fy}, cx {cx}, cy {cy} are not a pinhole"
        )));
    }
    let stride = mount.stride_px.max(1);
    let mut out = Vec::new();
    for v in (0..h).step_by(stride) {
        for u in (0..w).step_by(stride) {
            let mm = depth_mm.get_pixel(u, v).0[0];
            if mm == 0 {
                continue;
            }
            let z = mm as f64 / 1000.0;
            let x = (u as f64 - cx) * z / fx;
            let y_down = (v as f64 - cy) * z / fy;
            let above_floor = mount.height_m - y_down;
            if (mount.min_height_m..=mount.max_height_m).contains(&above_floor) {
                out.push([mount.offset_m.0 + z, mount.offset_m.1 - x]);
            }
        }
    }
    Ok(out)
}

/// A `nav_msgs/Odometry` as the guard's planar pose (position x, y and yaw).
pub fn guard_odometry(odometry: &Odometry) -> GuardOdometry {
    let p = &odometry.pose.pose;
    GuardOdometry {
        x_m: p.position.x,
        y_m: p.position.y,
        yaw_rad: p.orientation.yaw_rad(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            header: Header::default(),
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        }
    }

    #[test]
    fn raw_encodings_become_the_same_rgb() {
        let rgb = image("rgb8", 2, 1, 6, vec![10, 20, 30, 40, 50, 60]);
        let bgr = image("bgr8", 2, 1, 6, vec![30, 20, 10, 60, 50, 40]);
        let want: Vec<u8> = vec![10, 20, 30, 40, 50, 60];
        assert_eq!(image_to_rgb(&rgb).expect("rgb8").as_raw(), &want);
        assert_eq!(image_to_rgb(&bgr).expect("bgr8").as_raw(), &want);
        let mono = image("mono8", 2, 1, 2, vec![7, 9]);
        assert_eq!(
            image_to_rgb(&mono).expect("mono8").as_raw(),
            &vec![7, 7, 7, 9, 9, 9]
        );
        // Padded rows: step 8 for a 6-byte row.
        let padded = image("rgb8", 2, 2, 8, (0..16).collect());
        assert_eq!(
            image_to_rgb(&padded).expect("padded").as_raw(),
            &vec![0, 1, 2, 3, 4, 5, 8, 9, 10, 11, 12, 13]
        );
    }

    #[test]
    fn unknown_encodings_and_short_buffers_are_named() {
        let e = image_to_rgb(&image("16UC1", 2, 1, 4, vec![0; 4])).expect_err("16UC1");
        assert!(e.to_string().contains("16UC1"), "{e}");
        let e = image_to_rgb(&image("rgb8", 2, 2, 6, vec![0; 11])).expect_err("short");
        assert!(e.to_string().contains("11 bytes"), "{e}");
        let e = image_to_rgb(&image("rgb8", 2, 1, 5, vec![0; 6])).expect_err("step");
        assert!(e.to_string().contains("step 5"), "{e}");
        let e = compressed_to_rgb(&CompressedImage {
            format: "jpeg".into(),
            data: vec![1, 2, 3],
            ..CompressedImage::default()
        })
        .expect_err("not a jpeg");
        assert!(e.to_string().contains("jpeg"), "{e}");
    }

    #[test]
    fn a_compressed_image_cannot_claim_more_than_its_bytes_hold() {
        // The fuzzer's 79-byte PNG: a header of 67 108 931 × 2 16-bit pixels (268 MB), its
        // CRC made right (fuzzing builds of the png crate skip the check).
        let mut data = std::fs::read(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../fuzz/regressions/png16/header_claims_268mb.png"
        ))
        .expect("kept fuzz input");
        let crc = crc32fast::hash(&data[12..29]);
        data[29..33].copy_from_slice(&crc.to_be_bytes());
        let msg = CompressedImage {
            format: "png".into(),
            data,
            ..CompressedImage::default()
        };
        let e = compressed_to_rgb(&msg).expect_err("refused");
        assert!(e.to_string().contains("79 bytes"), "{e}");
        assert!(e.to_string().contains("limit"), "{e}");
    }

    #[test]
    fn compressed_png_decodes_to_its_pixels() {
        let rgb = RgbImage::from_raw(2, 1, vec![1, 2, 3, 4, 5, 6]).expect("2×1");
        let mut png = Vec::new();
        rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .expect("png");
        let msg = CompressedImage {
            format: "png".into(),
            data: png,
            ..CompressedImage::default()
        };
        assert_eq!(compressed_to_rgb(&msg).expect("decodes"), rgb);
    }

    #[test]
    fn the_path_is_in_the_robot_frame() {
        // Camera (x right 0.5, z forward 1) → robot (x forward 1, y left −0.5).
        let path = path_message(&[0.0, 0.5], &[1.0, 1.0], Header::default());
        let p = path.poses[1].pose;
        assert_eq!((p.position.x, p.position.y), (1.0, -0.5));
        // From (1, 0) to (1, −0.5): heading −90°.
        assert!((p.orientation.yaw_rad() + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(path.poses[0].pose.orientation.yaw_rad(), 0.0);
    }

    #[test]
    fn depth_pixels_unproject_through_the_intrinsics() {
        // 4×2 image, fx = fy = 2, cx = 2, cy = 1: pixel (3, 1) at 1 m is 0.5 m right, level
        // with the camera; pixel (0, 0) at 2 m is 2 m left and 1 m up (1.5 m above the floor:
        // too high); pixel (1, 1) is 0 (no return).
        let mut mm = image::ImageBuffer::from_pixel(4, 2, image::Luma([0u16]));
        mm.put_pixel(3, 1, image::Luma([1000]));
        mm.put_pixel(0, 0, image::Luma([2000]));
        let info = CameraInfo {
            width: 4,
            height: 2,
            k: [2.0, 0.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0],
            ..CameraInfo::default()
        };
        let mount = DepthMount {
            stride_px: 1,
            ..DepthMount::default()
        };
        let pts = depth_points(&mm, &info, &mount).expect("points");
        assert_eq!(pts, vec![[1.0, -0.5]]);
        let wrong = CameraInfo { width: 5, ..info };
        assert!(depth_points(&mm, &wrong, &mount).is_err());
    }

    #[test]
    fn scans_drop_missing_returns() {
        let scan = LaserScan {
            angle_min: -std::f32::consts::FRAC_PI_2,
            angle_increment: std::f32::consts::FRAC_PI_2,
            range_min: 0.1,
            range_max: 5.0,
            ranges: vec![1.0, f32::INFINITY, 2.0, 0.05, 9.0],
            ..LaserScan::default()
        };
        let pts = scan_points(&scan, (0.0, 0.0));
        assert_eq!(pts.len(), 2);
        // −90° at 1 m: (0, −1); +90° at 2 m: (0, 2).
        assert!(pts[0][0].abs() < 1e-6 && (pts[0][1] + 1.0).abs() < 1e-6);
        assert!(pts[1][0].abs() < 1e-6 && (pts[1][1] - 2.0).abs() < 1e-6);
    }
}
