//! Image normalisation shared by training and the runtime: `ToTensor` + ImageNet `Normalize`,
//! as the official code applies to every image it feeds the networks.

/// ImageNet channel means (RGB).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Row-major interleaved RGB8 pixels → channel-major `[3, height, width]` normalised floats.
pub fn normalise_rgb8_chw(rgb: &[u8], width: usize, height: usize) -> Vec<f32> {
    assert_eq!(
        rgb.len(),
        3 * width * height,
        "{} bytes for a {width}×{height} RGB image",
        rgb.len()
    );
    let plane = width * height;
    let mut chw = vec![0f32; 3 * plane];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * plane + i] = (px[c] as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    chw
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_pixel_by_hand() {
        let v = normalise_rgb8_chw(&[255, 0, 128], 1, 1);
        let expect = [
            (1.0 - 0.485) / 0.229,
            (0.0 - 0.456) / 0.224,
            (128.0 / 255.0 - 0.406) / 0.225,
        ];
        for (a, b) in v.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }
}
