//! Image normalisation shared by training and the runtime: `ToTensor` + ImageNet `Normalize`,
//! as the official code applies to every image it feeds the networks; and the most a
//! compressed image from elsewhere may make its reader allocate.

/// The most a compressed image (PNG or JPEG) of `file_bytes` bytes may allocate while it is
/// decoded: deflate expands at most 1032 to 1 (and a JPEG block costs at least two bits, 512 to
/// 1 as RGB), so real pixels fit in 1032 times the file; plus 16 MiB for the decoders' own
/// buffers, and never more than the image crate's default 512 MiB. A header that claims more
/// (79 bytes claiming 67 108 931 × 2 pixels) is refused before anything that size is
/// allocated.
pub fn decode_alloc_limit(file_bytes: usize) -> u64 {
    (file_bytes as u64)
        .saturating_mul(1032)
        .saturating_add(16 << 20)
        .min(512 << 20)
}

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
