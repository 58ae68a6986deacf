//! Camera images in, normalised tensors out. The channel order is part of the type: the
//! official ROS node reinterprets BGR bytes as RGB by mistake; here a BGR buffer says so.

use burn::tensor::{Device, Tensor, TensorData};
use image::imageops::FilterType;
use image::{ImageBuffer, Rgb};

use crate::error::InferError;

/// How the bytes of a frame are laid out (8 bits per channel, rows top to bottom).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelLayout {
    /// Red, green, blue.
    Rgb8,
    /// Blue, green, red (OpenCV, ROS `bgr8`).
    Bgr8,
    /// Red, green, blue, alpha (alpha ignored).
    Rgba8,
    /// Blue, green, red, alpha (alpha ignored).
    Bgra8,
    /// One grey channel, repeated to RGB.
    Gray8,
}

impl PixelLayout {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Rgba8 | Self::Bgra8 => 4,
            Self::Gray8 => 1,
        }
    }
}

/// A borrowed camera frame, made by [`ImageRef::new`], which checks the buffer against its
/// size and layout. Its fields are private, so no frame escapes that check:
///
/// ```compile_fail
/// use lelan_infer::{ImageRef, PixelLayout};
/// let frame = [0u8; 3];
/// let image = ImageRef { data: &frame, width: 640, height: 480, layout: PixelLayout::Rgb8 };
/// ```
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    /// Pixel bytes, `height` rows of `width` pixels, no row padding.
    data: &'a [u8],
    /// Width, pixels.
    width: usize,
    /// Height, pixels.
    height: usize,
    /// Channel order.
    layout: PixelLayout,
}

impl<'a> ImageRef<'a> {
    /// A frame over `data`, checked against its size.
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        layout: PixelLayout,
    ) -> Result<Self, InferError> {
        if width == 0 || height == 0 {
            return Err(InferError::EmptyImage { width, height });
        }
        let expected = width * height * layout.bytes_per_pixel();
        if data.len() != expected {
            return Err(InferError::ImageSize {
                width,
                height,
                layout,
                expected,
                found: data.len(),
            });
        }
        Ok(Self {
            data,
            width,
            height,
            layout,
        })
    }

    /// The pixel bytes, `height` rows of `width` pixels, no row padding.
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Width, pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Channel order.
    pub fn layout(&self) -> PixelLayout {
        self.layout
    }

    /// The frame as RGB8.
    pub fn to_rgb(&self) -> ImageBuffer<Rgb<u8>, Vec<u8>> {
        let n = self.layout.bytes_per_pixel();
        let mut rgb = Vec::with_capacity(self.width * self.height * 3);
        for px in self.data.chunks_exact(n) {
            let [r, g, b] = match self.layout {
                PixelLayout::Rgb8 | PixelLayout::Rgba8 => [px[0], px[1], px[2]],
                PixelLayout::Bgr8 | PixelLayout::Bgra8 => [px[2], px[1], px[0]],
                PixelLayout::Gray8 => [px[0]; 3],
            };
            rgb.extend_from_slice(&[r, g, b]);
        }
        ImageBuffer::from_raw(self.width as u32, self.height as u32, rgb).unwrap_or_else(|| {
            panic!(
                "RGB buffer of {}×{} has the wrong length",
                self.width, self.height
            )
        })
    }
}

/// Resizes to `side`×`side` with bicubic (Catmull-Rom, antialiased when shrinking) filtering,
/// as the official deployment's `PIL.Image.resize((side, side))` does (no crop; aspect not kept).
pub fn resize_square(
    rgb: &ImageBuffer<Rgb<u8>, Vec<u8>>,
    side: usize,
) -> ImageBuffer<Rgb<u8>, Vec<u8>> {
    if rgb.width() as usize == side && rgb.height() as usize == side {
        return rgb.clone();
    }
    image::imageops::resize(rgb, side as u32, side as u32, FilterType::CatmullRom)
}

/// `[1, 3, h, w]` ImageNet-normalised tensor of an RGB image (`ToTensor` + `Normalize`).
pub fn normalised_tensor(rgb: &ImageBuffer<Rgb<u8>, Vec<u8>>, device: &Device) -> Tensor<4> {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let chw = lelan_model::preprocess::normalise_rgb8_chw(rgb.as_raw(), w, h);
    Tensor::from_data(TensorData::new(chw, [1, 3, h, w]), device)
}

/// Decodes an image file (PNG or JPEG) to RGB8.
pub fn read_image(path: &std::path::Path) -> Result<ImageBuffer<Rgb<u8>, Vec<u8>>, InferError> {
    let img = image::open(path).map_err(|e| InferError::Decode {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    Ok(img.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_orders_give_the_same_rgb() {
        let rgb = [10u8, 20, 30, 40, 50, 60];
        let bgr = [30u8, 20, 10, 60, 50, 40];
        let bgra = [30u8, 20, 10, 255, 60, 50, 40, 255];
        let a = ImageRef::new(&rgb, 2, 1, PixelLayout::Rgb8)
            .expect("rgb")
            .to_rgb();
        let b = ImageRef::new(&bgr, 2, 1, PixelLayout::Bgr8)
            .expect("bgr")
            .to_rgb();
        let c = ImageRef::new(&bgra, 2, 1, PixelLayout::Bgra8)
            .expect("bgra")
            .to_rgb();
        assert_eq!(a, b);
        assert_eq!(a, c);
        assert_eq!(a.as_raw(), &rgb.to_vec());
    }

    #[test]
    fn bad_buffers_are_named() {
        let e = ImageRef::new(&[0u8; 10], 2, 2, PixelLayout::Rgb8).expect_err("too short");
        assert!(
            matches!(
                e,
                InferError::ImageSize {
                    expected: 12,
                    found: 10,
                    ..
                }
            ),
            "{e}"
        );
        assert!(matches!(
            ImageRef::new(&[], 0, 5, PixelLayout::Rgb8),
            Err(InferError::EmptyImage { .. })
        ));
    }

    #[test]
    fn tensor_is_channel_major_and_resize_keeps_uniform_images() {
        // 2×2 image, red = 255 in column 1 only: plane 0 row-major is [off, on, off, on].
        let img = ImageBuffer::from_fn(2, 2, |x, _| Rgb([x as u8 * 255, 0, 7]));
        let v = normalised_tensor(&img, &Device::flex())
            .into_data()
            .try_into_vec_as::<f32>()
            .expect("f32");
        let expect = lelan_model::preprocess::normalise_rgb8_chw(img.as_raw(), 2, 2);
        assert_eq!(v, expect);
        assert!(
            v[1] > v[0] && v[3] > v[2],
            "red plane first, row-major: {v:?}"
        );
        // A uniform image stays uniform through the resize.
        let grey = ImageBuffer::from_pixel(640, 480, Rgb([90u8, 90, 90]));
        let small = resize_square(&grey, 224);
        assert_eq!((small.width(), small.height()), (224, 224));
        assert!(small.pixels().all(|p| p.0 == [90, 90, 90]));
    }
}
