//! Segment: object masks and boxes, read from what a segmenter wrote (COCO RLE JSON) or from a
//! simulator walk's instance masks.

use std::path::{Path, PathBuf};

use super::{FrameInput, LabelError};

/// A binary mask, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// One flag per pixel, row-major.
    pub bits: Vec<bool>,
}

impl Mask {
    /// Pixels set.
    pub fn area(&self) -> usize {
        self.bits.iter().filter(|&&b| b).count()
    }

    /// The official box of the mask: `[top, bottom, left, right]` (rows and columns, bottom and
    /// right exclusive); `None` for an empty mask.
    pub fn bbox(&self) -> Option<[usize; 4]> {
        let (mut top, mut bottom, mut left, mut right) = (usize::MAX, 0, usize::MAX, 0);
        for (i, _) in self.bits.iter().enumerate().filter(|(_, b)| **b) {
            let (r, c) = (i / self.width, i % self.width);
            top = top.min(r);
            bottom = bottom.max(r + 1);
            left = left.min(c);
            right = right.max(c + 1);
        }
        (top != usize::MAX).then_some([top, bottom, left, right])
    }
}

/// One segmented object.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Its mask at the frame's size.
    pub mask: Mask,
    /// Detector confidence in [0, 1] (1 when the source gives none).
    pub score: f32,
    /// Instance id, when the source knows one (simulator masks).
    pub instance: Option<u16>,
}

/// The segment stage.
pub trait Segmenter {
    /// Objects in the frame.
    fn segment(&mut self, frame: &FrameInput) -> Result<Vec<Segment>, LabelError>;
    /// Where the segments come from, recorded with every label.
    fn source(&self) -> String;
}

/// Decodes COCO's compressed RLE string (pycocotools `rleFrString`) into run lengths.
pub fn rle_counts_from_string(s: &str) -> Result<Vec<u32>, String> {
    let bytes = s.as_bytes();
    let mut counts: Vec<i64> = Vec::new();
    let mut p = 0;
    while p < bytes.len() {
        let (mut x, mut k, mut more) = (0i64, 0u32, true);
        while more {
            let c = *bytes
                .get(p)
                .ok_or_else(|| format!("RLE string ends inside a count at byte {p}"))?
                as i64
                - 48;
            if !(0..64).contains(&c) {
                return Err(format!(
                    "RLE byte {p} is {:?}, not in '0'..'o'",
                    bytes[p] as char
                ));
            }
            if k >= 7 {
                // Seven 5-bit groups already make 35 bits, beyond any u32 run length.
                return Err(format!("RLE count at byte {p} runs past 35 bits"));
            }
            x |= (c & 0x1f) << (5 * k);
            more = c & 0x20 != 0;
            p += 1;
            k += 1;
            if !more && (c & 0x10) != 0 {
                x |= -1i64 << (5 * k);
            }
        }
        if counts.len() > 2 {
            // Both terms stay within ±2^35: no overflow.
            x += counts[counts.len() - 2];
            if !(0..=u32::MAX as i64).contains(&x) {
                return Err(format!(
                    "run length {x} ending at byte {p} is not in 0..=2^32-1"
                ));
            }
        }
        counts.push(x);
    }
    counts
        .into_iter()
        .map(|c| u32::try_from(c).map_err(|_| format!("negative run length {c}")))
        .collect()
}

/// Encodes run lengths as COCO's compressed RLE string (pycocotools `rleToString`).
pub fn rle_counts_to_string(counts: &[u32]) -> String {
    let mut s = String::new();
    for i in 0..counts.len() {
        let mut x = counts[i] as i64;
        if i > 2 {
            x -= counts[i - 2] as i64;
        }
        let mut more = true;
        while more {
            let mut c = x & 0x1f;
            x >>= 5;
            more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            s.push((c + 48) as u8 as char);
        }
    }
    s
}

/// The largest mask [`mask_from_rle`] builds, pixels (8192 × 8192): a size field that claims
/// more is refused before anything is allocated.
pub const MAX_MASK_PIXELS: u64 = 1 << 26;

/// A mask from COCO run lengths (column-major, starting with a run of zeros).
pub fn mask_from_rle(counts: &[u32], height: usize, width: usize) -> Result<Mask, String> {
    let pixels = (height as u64).saturating_mul(width as u64);
    if pixels > MAX_MASK_PIXELS {
        return Err(format!(
            "a {height}×{width} mask is larger than the {MAX_MASK_PIXELS} pixels allowed"
        ));
    }
    let total: u64 = counts.iter().map(|&c| c as u64).sum();
    if total != pixels {
        return Err(format!(
            "RLE runs cover {total} pixels, the mask has {height}×{width} = {pixels}"
        ));
    }
    let mut bits = vec![false; height * width];
    let (mut i, mut value) = (0usize, false);
    for &c in counts {
        for j in i..i + c as usize {
            if value {
                // Column-major index j → row j % h, column j / h.
                bits[(j % height) * width + j / height] = true;
            }
        }
        i += c as usize;
        value = !value;
    }
    Ok(Mask {
        width,
        height,
        bits,
    })
}

/// Segments a segmenter wrote: one JSON file per frame, `<dir>/<frame stem>.json`, holding a
/// list of `{"segmentation": {"size": [h, w], "counts": "<RLE string>" | [runs]}, "score": s}`
/// (COCO result format; the `score` is optional).
#[derive(Debug, Clone)]
pub struct CocoRleFiles {
    /// The folder of JSON files.
    pub dir: PathBuf,
}

#[derive(serde::Deserialize)]
struct CocoResult {
    segmentation: CocoRle,
    #[serde(default = "one")]
    score: f32,
}

fn one() -> f32 {
    1.0
}

#[derive(serde::Deserialize)]
struct CocoRle {
    size: [usize; 2],
    counts: CocoCounts,
}

#[derive(serde::Deserialize)]
#[serde(untagged)]
enum CocoCounts {
    Compressed(String),
    Runs(Vec<u32>),
}

impl Segmenter for CocoRleFiles {
    fn segment(&mut self, frame: &FrameInput) -> Result<Vec<Segment>, LabelError> {
        let path = self.dir.join(format!("{}.json", frame.stem));
        let text = std::fs::read_to_string(&path).map_err(|e| LabelError::io(&path, e))?;
        let results: Vec<CocoResult> =
            serde_json::from_str(&text).map_err(|e| LabelError::bad(&path, e.to_string()))?;
        let (w, h) = (frame.image.width() as usize, frame.image.height() as usize);
        results
            .into_iter()
            .enumerate()
            .map(|(k, r)| {
                let [rh, rw] = r.segmentation.size;
                if (rh, rw) != (h, w) {
                    return Err(LabelError::bad(
                        &path,
                        format!("segment {k} is {rw}×{rh}, the frame {w}×{h}"),
                    ));
                }
                let counts = match r.segmentation.counts {
                    CocoCounts::Compressed(s) => rle_counts_from_string(&s)
                        .map_err(|e| LabelError::bad(&path, format!("segment {k}: {e}")))?,
                    CocoCounts::Runs(v) => v,
                };
                let mask = mask_from_rle(&counts, h, w)
                    .map_err(|e| LabelError::bad(&path, format!("segment {k}: {e}")))?;
                Ok(Segment {
                    mask,
                    score: r.score,
                    instance: None,
                })
            })
            .collect()
    }

    fn source(&self) -> String {
        format!("coco-rle:{}", self.dir.display())
    }
}

/// Reads a 16-bit PNG (instance ids or millimetres) as `(width, height, values)`.
pub fn read_png16(path: &Path) -> Result<(usize, usize, Vec<u16>), LabelError> {
    let bytes = std::fs::read(path).map_err(|e| LabelError::bad(path, e.to_string()))?;
    decode_png16(&bytes, path)
}

/// [`read_png16`] of bytes already read; `path` is only used in messages. A header that
/// claims more pixels than the file's compressed data can hold is refused before anything that
/// size is allocated ([`lelan_model::preprocess::decode_alloc_limit`]).
pub fn decode_png16(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<u16>), LabelError> {
    let mut reader =
        image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(lelan_model::preprocess::decode_alloc_limit(bytes.len()));
    reader.limits(limits);
    let img = reader
        .decode()
        .map_err(|e| LabelError::bad(path, e.to_string()))?;
    let img = match img {
        image::DynamicImage::ImageLuma16(i) => i,
        other => {
            return Err(LabelError::bad(
                path,
                format!("expected a 16-bit greyscale PNG, found {:?}", other.color()),
            ));
        }
    };
    Ok((img.width() as usize, img.height() as usize, img.into_raw()))
}

/// Segments from a simulator walk's instance masks (`truth/instance/<stem>.png`): every
/// instance with at least `min_pixels` pixels.
#[derive(Debug, Clone)]
pub struct InstanceMasks {
    /// The folder of 16-bit instance PNGs.
    pub dir: PathBuf,
    /// Smallest mask kept, pixels.
    pub min_pixels: usize,
}

impl Segmenter for InstanceMasks {
    fn segment(&mut self, frame: &FrameInput) -> Result<Vec<Segment>, LabelError> {
        let path = self.dir.join(format!("{}.png", frame.stem));
        let (w, h, ids) = read_png16(&path)?;
        if (w, h) != (frame.image.width() as usize, frame.image.height() as usize) {
            return Err(LabelError::bad(
                &path,
                format!(
                    "mask is {w}×{h}, the frame {}×{}",
                    frame.image.width(),
                    frame.image.height()
                ),
            ));
        }
        let mut present: Vec<u16> = ids.iter().copied().filter(|&i| i != 0).collect();
        present.sort_unstable();
        present.dedup();
        Ok(present
            .into_iter()
            .map(|id| Segment {
                mask: Mask {
                    width: w,
                    height: h,
                    bits: ids.iter().map(|&i| i == id).collect(),
                },
                score: 1.0,
                instance: Some(id),
            })
            .filter(|s| s.mask.area() >= self.min_pixels)
            .collect())
    }

    fn source(&self) -> String {
        "sim-instance-masks".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_png_header_cannot_claim_more_than_its_data_holds() {
        use image::ImageEncoder;
        use image::codecs::png::{CompressionType, FilterType, PngEncoder};
        // An all-zero mask compresses about as far as deflate goes: the tightest real case.
        let (w, h) = (4000, 3000);
        let mut bytes = Vec::new();
        PngEncoder::new_with_quality(&mut bytes, CompressionType::Best, FilterType::Adaptive)
            .write_image(
                &vec![0; w * h * 2],
                w as u32,
                h as u32,
                image::ExtendedColorType::L16,
            )
            .expect("encode");
        let (dw, dh, values) = decode_png16(&bytes, Path::new("zeros.png")).expect("decodes");
        assert_eq!((dw, dh, values.len()), (w, h, w * h));
        assert!(values.iter().all(|&v| v == 0));
        // The fuzzer's 79 bytes: a 16-bit grey header of 67 108 931 × 2 pixels (268 MB).
        let mut claim = bytes[..33].to_vec();
        claim[16..24].copy_from_slice(&[0x04, 0x00, 0x00, 0x43, 0, 0, 0, 2]);
        let crc = crc32fast::hash(&claim[12..29]);
        claim[29..33].copy_from_slice(&crc.to_be_bytes());
        claim.extend_from_slice(&bytes[33..]);
        let err = decode_png16(&claim, Path::new("claim.png")).expect_err("refused");
        assert!(err.to_string().contains("claim.png"), "{err}");
        assert!(err.to_string().contains("limit"), "{err}");
        use lelan_model::preprocess::decode_alloc_limit;
        assert_eq!(decode_alloc_limit(79), 79 * 1032 + (16 << 20));
        assert_eq!(decode_alloc_limit(usize::MAX), 512 << 20);
    }

    #[test]
    fn rle_strings_follow_pycocotools() {
        // rleToString by hand: counts from the fourth on are stored as differences to the
        // count two before (`if (i > 2) x -= cnts[i-2]`), 5 bits per byte plus 48.
        assert_eq!(rle_counts_to_string(&[3, 2, 5]), "325");
        assert_eq!(rle_counts_from_string("325"), Ok(vec![3, 2, 5]));
        // A run of 40 needs two bytes: 40 = 8 + 1·32 → (8 | 0x20) + 48 = 'X', then 1 + 48 = '1'.
        assert_eq!(rle_counts_to_string(&[40]), "X1");
        // [10, 10, 2, 1]: the fourth is 1 − 10 = −9 → (−9 & 0x1f) + 48 = 23 + 48 = 'G'.
        assert_eq!(rle_counts_to_string(&[10, 10, 2, 1]), "::2G");
        assert_eq!(rle_counts_from_string("::2G"), Ok(vec![10, 10, 2, 1]));
        for counts in [vec![0, 7, 1, 300, 2, 5000, 1], vec![12, 1, 1, 1, 1]] {
            assert_eq!(
                rle_counts_from_string(&rle_counts_to_string(&counts)),
                Ok(counts)
            );
        }
        assert!(rle_counts_from_string("3\u{7f}").is_err());
    }

    #[test]
    fn rle_runs_are_column_major() {
        // 2×3 mask, runs [1, 2, 3]: column-major pixels 1 and 2 set → (1,0) and (0,1).
        let m = mask_from_rle(&[1, 2, 3], 2, 3).expect("valid");
        assert_eq!(m.bits, vec![false, true, false, true, false, false]);
        assert_eq!(m.bbox(), Some([0, 2, 0, 2]));
        assert!(mask_from_rle(&[1, 2], 2, 3).is_err());
    }
}
