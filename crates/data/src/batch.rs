//! Training samples drawn as the official loader draws them (reference §13.4), with one bug
//! fixed: the history frame is the previous frame of the same sequence (the official code's
//! `range(context)` starts at 0, so its "history" is the current frame again).

use image::imageops::FilterType;
use image::{ImageBuffer, Rgb, RgbImage};

use crate::format::official::Frame;

/// SplitMix64: a small seeded generator, so a run's draws are reproducible everywhere.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleRng(pub u64);

impl SampleRng {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform integer in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.uniform() * n as f64) as usize % n.max(1)
    }
}

/// How samples are drawn; defaults are the official loader's.
#[derive(Debug, Clone, PartialEq)]
pub struct SamplerConfig {
    /// Side of the stored images, pixels (224): the front view is columns `0..image_px`.
    pub image_px: usize,
    /// Side of the network input the augmented view is resized to (`None`: `image_px`).
    pub output_px: Option<usize>,
    /// Objects farther than this are rejected, metres (10).
    pub max_distance_m: f64,
    /// Maximum symmetric crop as fractions of the side `(vertical, horizontal)`: (0.2, 0.1),
    /// or (0.05, 0.05) for YouTube.
    pub crop_fraction: (f64, f64),
    /// Probability of a horizontal flip (0.5).
    pub flip_probability: f64,
    /// Probability that an object some relation singles out among its peers (same noun in
    /// the frame) is asked for by a relational prompt instead of a stored one
    /// ([`crate::relation`]: "go to the chair on the left", mirrored with the image); 0, the
    /// default, draws stored prompts only and leaves the draws of earlier runs unchanged.
    pub relation_probability: f64,
    /// How a relational prompt's description is drawn among those that hold: `false` (the
    /// default, and the draws of earlier runs) uniformly over the descriptions, so "next to"
    /// with its three phrasings comes three times as often as "on the left"; `true` a kind
    /// first ([`crate::relation::RelationKind`], uniformly over the kinds that hold), then one
    /// of its phrasings.
    pub relation_by_kind: bool,
    /// Probability that a drawn prompt made from one of the offline instructor's templates
    /// ([`crate::label::instruct::TEMPLATES`]) is reworded with one of [`PARAPHRASES`] around
    /// the same description ("go to the red chair" → "make your way to the red chair"), so
    /// that a text path learns to read the object, not the wording; 0, the default, leaves
    /// prompts and the draws of earlier runs unchanged.
    pub paraphrase_probability: f64,
    /// Rejections of one object's prompt/distance before another frame is drawn (5).
    pub rejections_per_frame: usize,
    /// Frames tried before giving up on a dataset with nothing valid (10 000).
    pub max_frames_tried: usize,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            image_px: 224,
            output_px: None,
            max_distance_m: 10.0,
            crop_fraction: (0.2, 0.1),
            flip_probability: 0.5,
            relation_probability: 0.0,
            relation_by_kind: false,
            paraphrase_probability: 0.0,
            rejections_per_frame: 5,
            max_frames_tried: 10_000,
        }
    }
}

/// One drawn sample, before any pixel is touched.
#[derive(Debug, Clone, PartialEq)]
pub struct Draw {
    /// Index of the frame in the sampler's list.
    pub frame: usize,
    /// Index of the previous frame of the same sequence (the frame itself if it is the first).
    pub previous: usize,
    /// Index of the object in the frame.
    pub object: usize,
    /// The prompt.
    pub prompt: String,
    /// Object crop `[top, bottom, left, right]` after the official clamping to [0, 223].
    pub bbox_px: [usize; 4],
    /// Target `(x right, z forward)`, metres, after the flip.
    pub target_m: (f64, f64),
    /// Symmetric crop `(rows, columns)` removed from each side, pixels.
    pub crop_px: (usize, usize),
    /// Whether the images are mirrored (and x negated).
    pub flip: bool,
}

/// Why no sample could be drawn.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SampleError {
    /// No frame is given.
    #[error("no frames to sample from")]
    NoFrames,
    /// Frame weights that do not fit the frames (one finite, non-negative weight per frame).
    #[error("{weights} sampling weights for {frames} frames (one finite weight ≥ 0 per frame)")]
    BadWeights {
        /// Weights given.
        weights: usize,
        /// Frames given.
        frames: usize,
    },
    /// Many frames were tried and none had a valid object.
    #[error(
        "{tried} frames tried without a valid object (detected, in the front view, within {max_distance_m} m, with a string prompt)"
    )]
    NothingValid {
        /// Frames tried.
        tried: usize,
        /// The distance limit.
        max_distance_m: f64,
    },
}

fn clamp_bbox(v: f64) -> usize {
    // Official: values in [0, 223) truncated, negatives → 0, ≥ 223 → 223.
    if v < 0.0 {
        0
    } else if v >= 223.0 {
        223
    } else {
        v as usize
    }
}

/// Draws samples from a list of frames.
#[derive(Debug)]
pub struct Sampler<'a> {
    frames: Vec<&'a Frame>,
    previous: Vec<usize>,
    /// Cumulative frame weights (mixing datasets); empty = uniform over frames, as the
    /// official loader draws.
    cumulative: Vec<f64>,
    /// Its settings.
    pub config: SamplerConfig,
}

impl<'a> Sampler<'a> {
    /// A sampler over `frames` (e.g. one split of a dataset).
    pub fn new(frames: Vec<&'a Frame>, config: SamplerConfig) -> Self {
        let position: std::collections::HashMap<(&str, usize), usize> = frames
            .iter()
            .enumerate()
            .map(|(i, f)| ((f.sequence.as_str(), f.index), i))
            .collect();
        let previous = frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                f.index
                    .checked_sub(1)
                    .and_then(|w| position.get(&(f.sequence.as_str(), w)).copied())
                    .unwrap_or(i)
            })
            .collect();
        Self {
            frames,
            previous,
            cumulative: Vec::new(),
            config,
        }
    }

    /// A sampler that draws frame `i` with probability proportional to `weights[i]` (to mix
    /// datasets: each frame gets its dataset's weight over its dataset's frame count).
    pub fn weighted(
        frames: Vec<&'a Frame>,
        weights: &[f64],
        config: SamplerConfig,
    ) -> Result<Self, SampleError> {
        if weights.len() != frames.len() || weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) {
            return Err(SampleError::BadWeights {
                weights: weights.len(),
                frames: frames.len(),
            });
        }
        let mut s = Self::new(frames, config);
        let mut total = 0.0;
        s.cumulative = weights
            .iter()
            .map(|w| {
                total += w;
                total
            })
            .collect();
        Ok(s)
    }

    fn pick_frame(&self, rng: &mut SampleRng) -> usize {
        match self.cumulative.last() {
            Some(&total) if total > 0.0 => {
                let u = rng.uniform() * total;
                self.cumulative
                    .partition_point(|&c| c <= u)
                    .min(self.frames.len() - 1)
            }
            _ => rng.below(self.frames.len()),
        }
    }

    /// The frames.
    pub fn frames(&self) -> &[&'a Frame] {
        &self.frames
    }

    /// Draws one sample: random frame, random valid object (drawn with replacement as many
    /// times as there are objects), random prompt, distance filter, crop and flip.
    pub fn draw(&self, rng: &mut SampleRng) -> Result<Draw, SampleError> {
        if self.frames.is_empty() {
            return Err(SampleError::NoFrames);
        }
        let c = &self.config;
        let side = c.image_px as f64;
        for _ in 0..c.max_frames_tried {
            let fi = self.pick_frame(rng);
            let frame = self.frames[fi];
            let n = frame.objects.len();
            let object = (0..n)
                .map(|_| rng.below(n.max(1)))
                .find(|&o| drawable(&frame.objects[o], side));
            let Some(oi) = object else { continue };
            let obj = &frame.objects[oi];
            for _ in 0..c.rejections_per_frame {
                let Some(prompt) = obj
                    .prompt
                    .get(rng.below(obj.prompt.len().max(1)))
                    .cloned()
                    .flatten()
                else {
                    continue;
                };
                let [x, _, z] = obj.pose_median;
                if x * x + z * z > c.max_distance_m * c.max_distance_m {
                    continue;
                }
                let crop_px = (
                    (side * c.crop_fraction.0 * rng.uniform()) as usize,
                    (side * c.crop_fraction.1 * rng.uniform()) as usize,
                );
                let flip = rng.uniform() < c.flip_probability;
                let prompt = if c.relation_probability > 0.0
                    && rng.uniform() < c.relation_probability
                {
                    relational_description(&frame.objects, oi, side, flip, c.relation_by_kind, rng)
                        .map(|d| template(rng).replacen("{}", &d, 1))
                        .unwrap_or(prompt)
                } else {
                    prompt
                };
                let prompt =
                    if c.paraphrase_probability > 0.0 && rng.uniform() < c.paraphrase_probability {
                        paraphrase(&prompt, rng).unwrap_or(prompt)
                    } else {
                        prompt
                    };
                return Ok(Draw {
                    frame: fi,
                    previous: self.previous[fi],
                    object: oi,
                    prompt,
                    bbox_px: obj.bbox.map(clamp_bbox),
                    target_m: (if flip { -x } else { x }, z),
                    crop_px,
                    flip,
                });
            }
        }
        Err(SampleError::NothingValid {
            tried: c.max_frames_tried,
            max_distance_m: c.max_distance_m,
        })
    }

    /// Up to `pairs` (relational prompt, plain prompt) pairs of the objects a relation singles
    /// out among their peers, drawn as [`Sampler::draw`] draws frames, objects and relations
    /// (detected, in the front view, within `max_distance_m`, mirrored half the time; by kind
    /// first with `relation_by_kind`): "go to the fridge near the grey monitor" beside "go to
    /// the fridge", the same template around the target's noun alone. What a text objective
    /// needs to say which object a relational prompt is about. Frames without such an object
    /// are passed over; at most `20 × pairs` frames are tried.
    pub fn relational_pairs(&self, pairs: usize, rng: &mut SampleRng) -> Vec<(String, String)> {
        let c = &self.config;
        let side = c.image_px as f64;
        let mut out = Vec::with_capacity(pairs);
        if self.frames.is_empty() {
            return out;
        }
        for _ in 0..pairs.saturating_mul(20) {
            if out.len() == pairs {
                break;
            }
            let frame = self.frames[self.pick_frame(rng)];
            let n = frame.objects.len();
            if n == 0 {
                continue;
            }
            let oi = rng.below(n);
            let obj = &frame.objects[oi];
            let [x, _, z] = obj.pose_median;
            let mirrored = rng.uniform() < 0.5;
            if !drawable(obj, side) || x * x + z * z > c.max_distance_m * c.max_distance_m {
                continue;
            }
            let Some(description) = obj.description.as_deref() else {
                continue;
            };
            let Some(relation) =
                relational_description(&frame.objects, oi, side, mirrored, c.relation_by_kind, rng)
            else {
                continue;
            };
            let template = template(rng);
            out.push((
                template.replacen("{}", &relation, 1),
                template.replacen("{}", crate::label::instruct::noun_of(description), 1),
            ));
        }
        out
    }

    /// The draw of object `object` of frame `frame` with `prompt`, without augmentation (no
    /// crop, no flip): what an evaluation on fixed samples feeds [`Sampler::assemble`].
    /// `None` when either index is out of range.
    pub fn fixed_draw(&self, frame: usize, object: usize, prompt: &str) -> Option<Draw> {
        let obj = self.frames.get(frame)?.objects.get(object)?;
        let [x, _, z] = obj.pose_median;
        Some(Draw {
            frame,
            previous: self.previous[frame],
            object,
            prompt: prompt.to_owned(),
            bbox_px: obj.bbox.map(clamp_bbox),
            target_m: (x, z),
            crop_px: (0, 0),
            flip: false,
        })
    }
}

/// Other wordings of a go-to instruction, for [`SamplerConfig::paraphrase_probability`]:
/// none of them is one of the simulator's evaluation templates (`lelan_sim::prompt`), so an
/// evaluation still asks in words the policy has not been trained on.
pub const PARAPHRASES: [&str; 24] = [
    "proceed to the {}",
    "travel to the {}",
    "make your way to the {}",
    "reach the {}",
    "roll over to the {}",
    "bring me to the {}",
    "steer toward the {}",
    "i need you to get to the {}",
    "would you go to the {}, please",
    "locate the {} and go there",
    "find the {}",
    "the {}",
    "{}",
    "go up to the {}",
    "move over to the {}",
    "get me to the {}",
    "continue to the {}",
    "your goal is the {}",
    "navigate over to the {} now",
    "please move toward the {}",
    "robot, go to the {}",
    "can you reach the {}",
    "stop at the {}",
    "go and stand by the {}",
];

/// `prompt` reworded: its description (what one of the offline instructor's templates
/// wraps) in a paraphrase drawn from [`PARAPHRASES`]; `None` when no template wraps it.
pub fn paraphrase(prompt: &str, rng: &mut SampleRng) -> Option<String> {
    let description = crate::label::instruct::TEMPLATES.iter().find_map(|t| {
        let (before, after) = t.split_once("{}")?;
        let d = prompt.strip_prefix(before)?.strip_suffix(after)?;
        (!d.trim().is_empty()).then_some(d)
    })?;
    Some(PARAPHRASES[rng.below(PARAPHRASES.len())].replacen("{}", description, 1))
}

/// One of the relational descriptions of object `object` ([`crate::relation::relations`]),
/// drawn uniformly, or a kind first when `by_kind`; `None` when none holds.
fn relational_description(
    objects: &[crate::format::official::OfficialObject],
    object: usize,
    front_px: f64,
    mirrored: bool,
    by_kind: bool,
    rng: &mut SampleRng,
) -> Option<String> {
    use crate::relation::RelationKind;
    let mut relations = crate::relation::relations(objects, object, front_px, mirrored);
    if relations.is_empty() {
        return None;
    }
    if by_kind {
        let kinds: Vec<RelationKind> = RelationKind::ALL
            .into_iter()
            .filter(|&k| relations.iter().any(|d| RelationKind::of(d) == Some(k)))
            .collect();
        let kind = kinds[rng.below(kinds.len())];
        relations.retain(|d| RelationKind::of(d) == Some(kind));
    }
    let pick = rng.below(relations.len());
    Some(relations.swap_remove(pick))
}

/// Whether `object` can be a sample's target: detected, and its box within the front view
/// (the first `front_px` columns).
fn drawable(object: &crate::format::official::OfficialObject, front_px: f64) -> bool {
    object.obj_detect && object.bbox[3] <= front_px
}

/// One of the offline instructor's templates, drawn uniformly.
fn template(rng: &mut SampleRng) -> &'static str {
    let templates = crate::label::instruct::TEMPLATES;
    templates[rng.below(templates.len())]
}

/// The augmentation of one image: take the front view (the first `front_px` columns of the
/// stored image), cut `crop_px` = (rows, columns) from each of its sides, resize to
/// `out_px`×`out_px` (bilinear), mirror if `flip`. `crop_px` is in stored pixels, as
/// [`Sampler::draw`] draws it from `image_px`.
pub fn augment(
    image: &RgbImage,
    crop_px: (usize, usize),
    flip: bool,
    front_px: usize,
    out_px: usize,
) -> RgbImage {
    let (v, h) = crop_px;
    let width = (image.width() as usize).min(front_px);
    let height = image.height() as usize;
    let (w, hh) = (
        width.saturating_sub(2 * h).max(1),
        height.saturating_sub(2 * v).max(1),
    );
    let view = image::imageops::crop_imm(image, h as u32, v as u32, w as u32, hh as u32).to_image();
    let resized =
        image::imageops::resize(&view, out_px as u32, out_px as u32, FilterType::Triangle);
    if flip {
        image::imageops::flip_horizontal(&resized)
    } else {
        resized
    }
}

/// The object crop `[top, bottom, left, right]` resized to `side`×`side` (aspect not kept),
/// mirrored with the frame.
pub fn object_crop(image: &RgbImage, bbox_px: [usize; 4], flip: bool, side: usize) -> RgbImage {
    let [top, bottom, left, right] = bbox_px;
    let (h, w) = (
        bottom.saturating_sub(top).max(1),
        right.saturating_sub(left).max(1),
    );
    let crop =
        image::imageops::crop_imm(image, left as u32, top as u32, w as u32, h as u32).to_image();
    let resized: ImageBuffer<Rgb<u8>, Vec<u8>> =
        image::imageops::resize(&crop, side as u32, side as u32, FilterType::Triangle);
    if flip {
        image::imageops::flip_horizontal(&resized)
    } else {
        resized
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::format::official::OfficialObject;
    use std::path::PathBuf;

    fn object(x: f64, z: f64, detect: bool, right: f64, prompt: Option<&str>) -> OfficialObject {
        OfficialObject {
            bbox: [10.0, 60.0, right - 50.0, right],
            obj_detect: detect,
            pose_median: [x, 0.3, z],
            prompt: vec![prompt.map(str::to_owned)],
            teacher: None,
            obstacles_m: Vec::new(),
            description: None,
        }
    }

    fn frame(seq: &str, index: usize, objects: Vec<OfficialObject>) -> Frame {
        Frame {
            sequence: seq.into(),
            index,
            image: PathBuf::new(),
            objects,
        }
    }

    /// The box of a white rectangle on black, found again in the augmented view: where
    /// [`augment`] puts its pixels is where [`view_box`] says the box is, within a pixel of the
    /// 96-pixel view, with and without the flip.
    #[test]
    fn the_view_box_is_where_augment_puts_the_object() {
        let (front, height) = (224usize, 224usize);
        // A stored image wider than its front view: columns past 224 are not the front.
        let mut img = RgbImage::new(300, height as u32);
        let bbox_px = [56usize, 112, 100, 150];
        for y in bbox_px[0]..bbox_px[1] {
            for x in bbox_px[2]..bbox_px[3] {
                img.put_pixel(x as u32, y as u32, image::Rgb([255, 255, 255]));
            }
        }
        for flip in [false, true] {
            let draw = Draw {
                frame: 0,
                previous: 0,
                object: 0,
                prompt: String::new(),
                bbox_px,
                target_m: (0.0, 1.0),
                crop_px: (20, 10),
                flip,
            };
            let out = 96usize;
            let view = augment(&img, draw.crop_px, flip, front, out);
            let bright = |x: usize, y: usize| view.get_pixel(x as u32, y as u32).0[0] > 127;
            let rows: Vec<usize> = (0..out)
                .filter(|&y| (0..out).any(|x| bright(x, y)))
                .collect();
            let cols: Vec<usize> = (0..out)
                .filter(|&x| (0..out).any(|y| bright(x, y)))
                .collect();
            let found = [
                rows[0] as f32 / out as f32,
                (rows[rows.len() - 1] + 1) as f32 / out as f32,
                cols[0] as f32 / out as f32,
                (cols[cols.len() - 1] + 1) as f32 / out as f32,
            ];
            let said = view_box(&draw, front, height);
            // Closed form without the flip: (56 − 20) / 184, (112 − 20) / 184, (100 − 10) / 204,
            // (150 − 10) / 204.
            let closed = [36.0 / 184.0, 92.0 / 184.0, 90.0 / 204.0, 140.0 / 204.0];
            let closed = if flip {
                [closed[0], closed[1], 1.0 - closed[3], 1.0 - closed[2]]
            } else {
                closed
            };
            for k in 0..4 {
                assert!((said[k] - closed[k]).abs() < 1e-6, "flip {flip}: {said:?}");
                assert!(
                    (said[k] - found[k]).abs() <= 1.0 / out as f32,
                    "flip {flip}: view_box {said:?}, pixels {found:?}"
                );
            }
        }
    }

    #[test]
    fn only_valid_objects_are_drawn_and_the_flip_negates_x() {
        let frames = [
            frame(
                "a",
                0,
                vec![
                    object(1.0, 2.0, true, 100.0, Some("go to the chair")),
                    object(9.0, 9.0, true, 100.0, Some("too far")),
                    object(0.5, 1.0, false, 100.0, Some("not detected")),
                ],
            ),
            frame(
                "a",
                1,
                vec![
                    object(0.2, 3.0, true, 300.0, Some("back half")),
                    object(0.7, 4.0, true, 224.0, None),
                ],
            ),
        ];
        let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
        let mut rng = SampleRng(7);
        let mut flips = 0;
        for _ in 0..400 {
            let d = sampler.draw(&mut rng).expect("a valid object exists");
            assert_eq!(
                (d.frame, d.object, d.prompt.as_str()),
                (0, 0, "go to the chair")
            );
            assert_eq!(d.target_m, (if d.flip { -1.0 } else { 1.0 }, 2.0));
            assert!(d.crop_px.0 <= 44 && d.crop_px.1 <= 22, "{:?}", d.crop_px);
            flips += usize::from(d.flip);
        }
        assert!((150..250).contains(&flips), "flip rate {flips}/400");
        // Same seed, same draws.
        let (mut a, mut b) = (SampleRng(3), SampleRng(3));
        assert_eq!(sampler.draw(&mut a), sampler.draw(&mut b));
    }

    #[test]
    fn a_paraphrase_keeps_the_description_in_other_words() {
        let mut rng = SampleRng(5);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..400 {
            let p = paraphrase(
                "please go over to the white and grey chair that is in this room",
                &mut rng,
            )
            .expect("a template wraps it");
            assert!(p.contains("white and grey chair"), "{p}");
            seen.insert(p);
        }
        assert_eq!(seen.len(), PARAPHRASES.len(), "every wording is drawn");
        assert_eq!(
            paraphrase("go to the chair on the left", &mut rng)
                .map(|p| p.contains("chair on the left")),
            Some(true)
        );
        assert_eq!(paraphrase("drive to the red chair", &mut rng), None);
        assert_eq!(paraphrase("go to the ", &mut rng), None);
    }

    #[test]
    fn relational_prompts_name_the_side_the_mirrored_image_shows() {
        let chair = |x: f64, colour: &str| OfficialObject {
            description: Some(format!("{colour} chair")),
            ..object(
                x,
                2.0,
                true,
                100.0,
                Some(&format!("go to the {colour} chair")),
            )
        };
        let frames = [frame("a", 0, vec![chair(-0.5, "red"), chair(0.5, "blue")])];
        let config = SamplerConfig {
            relation_probability: 1.0,
            ..SamplerConfig::default()
        };
        let sampler = Sampler::new(frames.iter().collect(), config);
        let mut rng = SampleRng(11);
        let mut flips = 0;
        for _ in 0..200 {
            let d = sampler.draw(&mut rng).expect("a draw");
            // Object 0 stands left of the camera; a mirrored image shows it on the right.
            let shown_left = (d.object == 0) != d.flip;
            let side = if shown_left { "left" } else { "right" };
            let description = format!("chair on the {side}");
            assert!(
                crate::label::instruct::TEMPLATES
                    .iter()
                    .any(|t| d.prompt == t.replacen("{}", &description, 1)),
                "object {} flip {}: {:?}",
                d.object,
                d.flip,
                d.prompt
            );
            assert_eq!(d.target_m.0 < 0.0, shown_left);
            flips += usize::from(d.flip);
        }
        assert!((60..140).contains(&flips), "flip rate {flips}/200");
        // Without relational prompts the stored ones are drawn.
        let plain = Sampler::new(frames.iter().collect(), SamplerConfig::default());
        let d = plain.draw(&mut rng).expect("a draw");
        assert!(d.prompt == "go to the red chair" || d.prompt == "go to the blue chair");
    }

    #[test]
    fn relational_pairs_put_the_relation_and_the_noun_in_one_template() {
        // Two chairs and a lamp: each chair is singled out (left / right, nearest, next to
        // the lamp); the lamp has no peer, so no pair is about it.
        let described = |x: f64, z: f64, d: &str| OfficialObject {
            description: Some(d.into()),
            ..object(x, z, true, 100.0, Some(&format!("go to the {d}")))
        };
        let frames = [frame(
            "a",
            0,
            vec![
                described(-0.5, 2.0, "red chair"),
                described(0.6, 3.5, "blue chair"),
                described(-0.9, 2.2, "white lamp"),
            ],
        )];
        let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
        let pairs = sampler.relational_pairs(64, &mut SampleRng(5));
        assert_eq!(pairs.len(), 64);
        let mut seen = std::collections::BTreeSet::new();
        for (relational, plain) in &pairs {
            let template = crate::label::instruct::TEMPLATES
                .iter()
                .find(|t| plain == &t.replacen("{}", "chair", 1))
                .unwrap_or_else(|| panic!("{plain:?} is not a template around the noun"));
            let (before, after) = template.split_once("{}").expect("a slot");
            let description = relational
                .strip_prefix(before)
                .and_then(|r| r.strip_suffix(after))
                .unwrap_or_else(|| panic!("{relational:?} is not in {template:?}"));
            assert!(description.contains("chair") && description != "chair");
            seen.insert(description.to_string());
        }
        // The left chair is nearer, left, and next to the lamp; the right one is on the right.
        for d in [
            "nearest chair",
            "chair on the left",
            "chair on the right",
            "chair next to the white lamp",
        ] {
            assert!(seen.contains(d), "{d:?} never drawn: {seen:?}");
        }
        // A frame where nothing has a peer gives none, without looping forever.
        let alone = [frame("b", 0, vec![described(0.0, 2.0, "red chair")])];
        let sampler = Sampler::new(alone.iter().collect(), SamplerConfig::default());
        assert!(sampler.relational_pairs(8, &mut SampleRng(5)).is_empty());
    }

    #[test]
    fn relational_kinds_are_drawn_as_configured() {
        // The left chair has all three kinds: next to the suitcase (three phrasings), nearest
        // (two), on the left (one). Over descriptions they come 3 : 2 : 1, over kinds 1 : 1 : 1.
        let described = |x: f64, z: f64, what: &str| OfficialObject {
            description: Some(what.into()),
            ..object(x, z, true, 100.0, Some(&format!("go to the {what}")))
        };
        let objects = vec![
            described(-0.5, 2.0, "red chair"),
            described(0.5, 4.0, "blue chair"),
            described(-1.2, 2.3, "black suitcase"),
        ];
        let frames = [frame("a", 0, objects)];
        let shares = |by_kind: bool| {
            let config = SamplerConfig {
                relation_probability: 1.0,
                relation_by_kind: by_kind,
                flip_probability: 0.0,
                ..SamplerConfig::default()
            };
            let sampler = Sampler::new(frames.iter().collect(), config);
            let mut rng = SampleRng(5);
            let mut counts = [0usize; 3];
            let mut red = 0;
            for _ in 0..20_000 {
                let d = sampler.draw(&mut rng).expect("a draw");
                if d.object != 0 {
                    continue;
                }
                red += 1;
                let kind = crate::relation::RelationKind::of(&d.prompt)
                    .unwrap_or_else(|| panic!("{:?}", d.prompt));
                counts[kind.index()] += 1;
            }
            counts.map(|c| c as f64 / red as f64)
        };
        // Thousands of draws of the red chair: a share's standard error is under 0.01.
        let near =
            |got: [f64; 3], want: [f64; 3]| got.iter().zip(want).all(|(g, w)| (g - w).abs() < 0.03);
        let (old, new) = (shares(false), shares(true));
        assert!(near(old, [3.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0]), "{old:?}");
        assert!(near(new, [1.0 / 3.0; 3]), "{new:?}");
    }

    #[test]
    fn previous_frame_is_the_previous_frame_of_the_sequence() {
        let frames = [
            frame("a", 0, vec![]),
            frame("a", 1, vec![]),
            frame("b", 1, vec![]),
            frame("b", 2, vec![]),
        ];
        let sampler = Sampler::new(frames.iter().collect(), SamplerConfig::default());
        assert_eq!(sampler.previous, vec![0, 0, 2, 2]);
        assert!(matches!(
            sampler.draw(&mut SampleRng(1)),
            Err(SampleError::NothingValid { .. })
        ));
        assert_eq!(clamp_bbox(-3.0), 0);
        assert_eq!(clamp_bbox(222.7), 222);
        assert_eq!(clamp_bbox(300.0), 223);
    }

    #[test]
    fn augmentation_crops_resizes_and_mirrors() {
        let img = ImageBuffer::from_fn(224, 224, |x, _| Rgb([x as u8, 0, 0]));
        let plain = augment(&img, (0, 0), false, 224, 224);
        assert_eq!(plain, img, "no crop, no flip: unchanged");
        let flipped = augment(&img, (0, 0), true, 224, 224);
        assert_eq!(flipped.get_pixel(0, 5).0[0], 223);
        // Cropping 22 columns each side and resizing stretches the middle 180 columns.
        let cropped = augment(&img, (0, 22), false, 224, 224);
        assert!(cropped.get_pixel(0, 0).0[0] >= 21 && cropped.get_pixel(0, 0).0[0] <= 23);
        // A 96-pixel network input sees the whole 224-pixel front view: output column j
        // samples stored column (j + 0.5)·224/96 − 0.5 (the bilinear filter's centre).
        let small = augment(&img, (0, 0), false, 224, 96);
        assert_eq!((small.width(), small.height()), (96, 96));
        for j in [0u32, 20, 47, 70, 95] {
            let centre = (j as f64 + 0.5) * 224.0 / 96.0 - 0.5;
            let got = small.get_pixel(j, 50).0[0] as f64;
            assert!(
                (got - centre).abs() <= 1.0,
                "column {j}: {got} vs {centre:.1}"
            );
        }
        // A wider stored image (front view + more): only its first 224 columns count.
        let wide = ImageBuffer::from_fn(448, 224, |x, _| Rgb([(x / 2) as u8, 0, 0]));
        let front = augment(&wide, (0, 0), false, 224, 96);
        assert!(
            front.get_pixel(95, 0).0[0] <= 112,
            "{:?}",
            front.get_pixel(95, 0)
        );
        let c = object_crop(&img, [0, 50, 100, 150], false, 224);
        assert_eq!((c.width(), c.height()), (224, 224));
        assert!(c.get_pixel(0, 0).0[0] >= 99 && c.get_pixel(223, 0).0[0] <= 150);
    }
}

/// A batch ready for the policy.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Current images `[batch, 3, S, S]`, augmented, ImageNet-normalised.
    pub image: burn::tensor::Tensor<4>,
    /// History stacks `[batch, 3·(context + 1), s, s]` (oldest first), when asked for.
    pub history: Option<burn::tensor::Tensor<4>>,
    /// Targets `[batch, 2]` as `(x, z)` metres.
    pub target_m: burn::tensor::Tensor<2>,
    /// The prompts, one per sample.
    pub prompts: Vec<String>,
    /// Teacher waypoints `[batch, 8, 2]` (forward, left) / 0.12 m, left negated for flipped
    /// samples; zeros where the object has none.
    pub teacher: burn::tensor::Tensor<3>,
    /// `[batch]`: 1 where the sample's object has a teacher, else 0.
    pub teacher_valid: burn::tensor::Tensor<1>,
    /// Obstacle points in the corridor to each sample's object `[batch, points, 2]`, robot
    /// frame `(forward, left)` metres, left negated for flipped samples; `points` is the most
    /// any sample has (at least 1), the rest zeros.
    pub obstacles_m: burn::tensor::Tensor<3>,
    /// `[batch, points]`: 1 for a real point of [`Batch::obstacles_m`], 0 for padding.
    pub obstacles_valid: burn::tensor::Tensor<2>,
    /// `[batch, 4]`: each sample's object box `(top, bottom, left, right)` in the augmented
    /// image, as fractions of its side (after the crop and the flip), clamped to [0, 1].
    pub target_box: burn::tensor::Tensor<2>,
}

/// Waypoints per teacher trajectory.
pub const TEACHER_STEPS: usize = 8;

/// Why a batch could not be assembled.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BatchError {
    /// An image file could not be decoded.
    #[error("{path}: cannot decode image: {reason}")]
    Image {
        /// The image file.
        path: std::path::PathBuf,
        /// The decoder's message.
        reason: String,
    },
    /// No samples were drawn.
    #[error("a batch needs at least one sample")]
    Empty,
}

fn load(path: &std::path::Path) -> Result<RgbImage, BatchError> {
    image::open(path)
        .map(|i| i.to_rgb8())
        .map_err(|e| BatchError::Image {
            path: path.to_owned(),
            reason: e.to_string(),
        })
}

/// `images` ImageNet-normalised, channel-major, one after another.
fn normalised(images: &[RgbImage], side: usize, out: &mut Vec<f32>) {
    for img in images {
        out.extend(lelan_model::preprocess::normalise_rgb8_chw(
            img.as_raw(),
            side,
            side,
        ));
    }
}

/// A batch decoded and augmented in host memory, not yet on a device: what
/// [`Sampler::assemble_host`] makes (on any thread; it is `Send`) and
/// [`HostBatch::to_device`] turns into a [`Batch`]. Its fields are [`Batch`]'s, flattened.
#[derive(Debug, Clone, PartialEq)]
pub struct HostBatch {
    /// Samples.
    pub samples: usize,
    /// Side of the current images.
    pub side: usize,
    /// `[samples, 3, side, side]`.
    pub image: Vec<f32>,
    /// `[samples, 3 · frames, h, h]` and `h`, when asked for.
    pub history: Option<(Vec<f32>, usize)>,
    /// `[samples, 2]`.
    pub target_m: Vec<f32>,
    /// One per sample.
    pub prompts: Vec<String>,
    /// `[samples, TEACHER_STEPS, 2]`.
    pub teacher: Vec<f32>,
    /// `[samples]`.
    pub teacher_valid: Vec<f32>,
    /// Points per sample (at least 1).
    pub points: usize,
    /// `[samples, points, 2]`.
    pub obstacles_m: Vec<f32>,
    /// `[samples, points]`.
    pub obstacles_valid: Vec<f32>,
    /// `[samples, 4]`.
    pub target_box: Vec<f32>,
}

impl HostBatch {
    /// The batch on `device`.
    pub fn to_device(self, device: &burn::tensor::Device) -> Batch {
        use burn::tensor::{Tensor, TensorData};
        let (n, side, points) = (self.samples, self.side, self.points);
        Batch {
            image: Tensor::from_data(TensorData::new(self.image, [n, 3, side, side]), device),
            history: self.history.map(|(h, px)| {
                let channels = h.len() / (n * px * px);
                Tensor::from_data(TensorData::new(h, [n, channels, px, px]), device)
            }),
            target_m: Tensor::from_data(TensorData::new(self.target_m, [n, 2]), device),
            prompts: self.prompts,
            teacher: Tensor::from_data(
                TensorData::new(self.teacher, [n, TEACHER_STEPS, 2]),
                device,
            ),
            teacher_valid: Tensor::from_data(TensorData::new(self.teacher_valid, [n]), device),
            obstacles_m: Tensor::from_data(
                TensorData::new(self.obstacles_m, [n, points, 2]),
                device,
            ),
            obstacles_valid: Tensor::from_data(
                TensorData::new(self.obstacles_valid, [n, points]),
                device,
            ),
            target_box: Tensor::from_data(TensorData::new(self.target_box, [n, 4]), device),
        }
    }
}

impl Sampler<'_> {
    /// Decodes, augments and stacks the draws. With `history_px`, each sample also gets its
    /// `[previous, current]` frames at that side (the `lelan_col` input), augmented alike.
    pub fn assemble(
        &self,
        draws: &[Draw],
        history_px: Option<usize>,
        device: &burn::tensor::Device,
    ) -> Result<Batch, BatchError> {
        Ok(self.assemble_host(draws, history_px)?.to_device(device))
    }

    /// [`Sampler::assemble`] up to the device: the decoding and augmentation, which need no
    /// device and can run on another thread while the device works on the previous batch.
    pub fn assemble_host(
        &self,
        draws: &[Draw],
        history_px: Option<usize>,
    ) -> Result<HostBatch, BatchError> {
        if draws.is_empty() {
            return Err(BatchError::Empty);
        }
        let front = self.config.image_px;
        let side = self.config.output_px.unwrap_or(front);
        let (mut images, mut histories, mut targets, mut prompts) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut teacher, mut valid, mut boxes) = (Vec::new(), Vec::new(), Vec::new());
        for d in draws {
            let current = load(&self.frames[d.frame].image)?;
            let width = (current.width() as usize).min(front);
            boxes.extend(view_box(d, width, current.height() as usize));
            let augmented = augment(&current, d.crop_px, d.flip, front, side);
            normalised(std::slice::from_ref(&augmented), side, &mut images);
            if let Some(h) = history_px {
                let previous = if d.previous == d.frame {
                    current.clone()
                } else {
                    load(&self.frames[d.previous].image)?
                };
                let frames: Vec<RgbImage> = [previous, current]
                    .iter()
                    .map(|f| {
                        image::imageops::resize(
                            &augment(f, d.crop_px, d.flip, front, side),
                            h as u32,
                            h as u32,
                            FilterType::Triangle,
                        )
                    })
                    .collect();
                normalised(&frames, h, &mut histories);
            }
            targets.extend([d.target_m.0 as f32, d.target_m.1 as f32]);
            prompts.push(d.prompt.clone());
            match self.frames[d.frame].objects[d.object].teacher.as_deref() {
                Some(t) if t.len() >= TEACHER_STEPS => {
                    for p in &t[..TEACHER_STEPS] {
                        teacher.extend([p[0] as f32, if d.flip { -p[1] } else { p[1] } as f32]);
                    }
                    valid.push(1.0f32);
                }
                _ => {
                    teacher.extend([0.0f32; 2 * TEACHER_STEPS]);
                    valid.push(0.0);
                }
            }
        }
        let n = draws.len();
        let points = |d: &Draw| &self.frames[d.frame].objects[d.object].obstacles_m;
        let most = draws
            .iter()
            .map(|d| points(d).len())
            .max()
            .unwrap_or(0)
            .max(1);
        let (mut obstacles, mut present) = (Vec::with_capacity(n * most * 2), Vec::new());
        for d in draws {
            let p = points(d);
            for o in p {
                obstacles.extend([o[0] as f32, if d.flip { -o[1] } else { o[1] } as f32]);
            }
            obstacles.extend(std::iter::repeat_n(0.0f32, 2 * (most - p.len())));
            present.extend((0..most).map(|k| if k < p.len() { 1.0f32 } else { 0.0 }));
        }
        Ok(HostBatch {
            samples: n,
            side,
            image: images,
            history: history_px.map(|h| (histories, h)),
            target_m: targets,
            prompts,
            teacher,
            teacher_valid: valid,
            points: most,
            obstacles_m: obstacles,
            obstacles_valid: present,
            target_box: boxes,
        })
    }
}

/// `draw`'s object box `(top, bottom, left, right)` in the view [`augment`] makes of a stored
/// image whose front view is `width` × `height` pixels: fractions of the view's side after
/// the crop, mirrored with a flip, clamped to [0, 1].
pub fn view_box(draw: &Draw, width: usize, height: usize) -> [f32; 4] {
    let [top, bottom, left, right] = draw.bbox_px.map(|v| v as f64);
    let (v, h) = (draw.crop_px.0 as f64, draw.crop_px.1 as f64);
    let rows = (height as f64 - 2.0 * v).max(1.0);
    let columns = (width as f64 - 2.0 * h).max(1.0);
    let fraction = |p: f64, start: f64, span: f64| ((p - start) / span).clamp(0.0, 1.0) as f32;
    let (l, r) = (fraction(left, h, columns), fraction(right, h, columns));
    let (l, r) = if draw.flip {
        (1.0 - r, 1.0 - l)
    } else {
        (l, r)
    };
    [fraction(top, v, rows), fraction(bottom, v, rows), l, r]
}
