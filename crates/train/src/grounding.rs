//! Whether a policy follows its prompt: held-out frames where the prompt decides the goal.
//!
//! J_pose and the end error reward two skills at once: steering toward what is in view, and
//! choosing the object the words name. A policy can lower both with the first alone; the
//! default policy of 2026-12-17 did (weights/README.md). This metric measures the second. On
//! frames with two or more objects the sampler would use (detected, in the front view, with a
//! string prompt), all within `max_distance_m`, pairwise at least `min_bearing_gap_rad` apart
//! in bearing and named by different first prompts, the policy is asked for each object in
//! turn, with that object's first prompt and the image as stored (no crop, no flip). A prompt
//! counts as *followed* when the predicted end point lies strictly nearer (in `(x, z)`) the
//! named object than every other candidate of the frame.
//!
//! A policy that ignores its prompt predicts one end point per frame, which is strictly
//! nearest to at most one candidate: it follows at most one prompt per frame, so its rate is
//! at most frames / prompts, the *chance* level reported beside the rate
//! ([`GroundingStats::chance`]).

use burn::module::Module;
use lelan_data::batch::Sampler;
use lelan_data::format::official::Frame;

use crate::Trainer;

/// Per frame, the predicted end point of each of its prompts, metres.
type EndPoints = Vec<Vec<(f64, f64)>>;

/// What a grounding head did with one candidate: whether it pointed at the candidate's box,
/// and the cells of its grid the box covers.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadCall {
    /// The largest logit lies on a cell the box covers.
    pub hit: bool,
    /// Per cell (position `y·side + x`), whether the box covers it.
    pub covered: Vec<bool>,
}

/// Per frame, per candidate: what the grounding head did (`None` without a head, or for a box
/// without area).
pub type Pointed = Vec<Vec<Option<HeadCall>>>;

/// Which frames the metric uses; defaults are ours.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundingConfig {
    /// At most this many frames, spread evenly over the qualifying ones (64).
    pub max_frames: usize,
    /// Candidates farther than this are left out, metres (5: a little beyond the 4 m that
    /// `tiny()`'s 24 steps of 0.333 s at 0.5 m/s can reach).
    pub max_distance_m: f64,
    /// Smallest bearing difference between two candidates of one frame, radians (0.15,
    /// about 9°); a frame with a closer pair is left out.
    pub min_bearing_gap_rad: f64,
    /// Ask relational prompts instead (false): on frames with two or more objects of one
    /// noun, each of which a relation singles out (`lelan_data::relation`), each of them is
    /// asked for by its first relation in the first go-to template ("go to the chair on the
    /// left"), and followed means nearest among that noun's objects.
    pub relational: bool,
    /// Ask each object by its description in these wordings instead of its stored prompt
    /// (the `k`-th candidate of frame `f` in wording `(f + k) mod n`; empty, the default:
    /// stored prompts), e.g. [`lelan_data::label::instruct::EVALUATION_WORDINGS`], to see
    /// whether the text path reads the object or the training templates. Not with
    /// `relational`.
    pub wordings: Vec<&'static str>,
}

impl Default for GroundingConfig {
    fn default() -> Self {
        Self {
            max_frames: 64,
            max_distance_m: 5.0,
            min_bearing_gap_rad: 0.15,
            relational: false,
            wordings: Vec::new(),
        }
    }
}

/// One frame of the metric: its candidates, each with the prompt it is asked with.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundingFrame {
    /// Index in the frame list the selection ran on.
    pub frame: usize,
    /// Object indices in the frame.
    pub objects: Vec<usize>,
    /// Each object's first prompt.
    pub prompts: Vec<String>,
    /// Each object's `(x right, z forward)`, metres.
    pub targets_m: Vec<(f64, f64)>,
}

/// Prompts followed on the metric's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GroundingStats {
    /// Frames used.
    pub frames: usize,
    /// Prompts asked (the candidates of all frames).
    pub prompts: usize,
    /// Prompts whose predicted end point was strictly nearest the named object.
    pub followed: usize,
    /// For a policy with a grounding head, prompts whose largest grounding logit lies on the
    /// named object's box (of `prompts`).
    pub pointed: Option<usize>,
    /// The most of them a head deaf to the prompt could point at ([`blind_pointing_bound`]).
    pub pointed_blind: Option<usize>,
}

impl GroundingStats {
    /// Share of prompts followed (NaN without frames).
    pub fn rate(&self) -> f64 {
        self.followed as f64 / self.prompts as f64
    }

    /// The most a prompt-blind policy can reach: frames / prompts (NaN without frames).
    pub fn chance(&self) -> f64 {
        self.frames as f64 / self.prompts as f64
    }
}

/// Relational prompts of one kind ([`lelan_data::relation::RelationKind`]) followed, beside
/// a prompt-blind reference on the same frames: the same policy asked for the noun alone
/// ("go to the chair"), one end point per frame, scored against each relational prompt's
/// object as if it had followed it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RelationTally {
    /// Prompts of this kind asked.
    pub prompts: usize,
    /// Of them, followed.
    pub followed: usize,
    /// Of them, whose object the noun-alone end point lies strictly nearest.
    pub blind_followed: usize,
    /// For a policy with a grounding head, of them, those whose largest grounding logit lies
    /// on the object's box.
    pub pointed: Option<usize>,
}

/// How many of `pointed` are hits, over the candidates `keep` accepts; `None` when the policy
/// has no head.
fn count_pointed(
    frames: &[GroundingFrame],
    pointed: &Pointed,
    keep: impl Fn(&str) -> bool,
) -> Option<usize> {
    let mut any = false;
    let mut hits = 0;
    for (f, p) in frames.iter().zip(pointed) {
        for (prompt, call) in f.prompts.iter().zip(p) {
            if let Some(call) = call
                && keep(prompt)
            {
                any = true;
                hits += usize::from(call.hit);
            }
        }
    }
    any.then_some(hits)
}

/// The most candidates a grounding head that ignores the prompt could point at: it points at
/// the same cell for every candidate of a frame, so per frame at most the largest number of
/// candidates whose boxes cover one cell, summed over the frames; `None` without a head.
pub fn blind_pointing_bound(pointed: &Pointed) -> Option<usize> {
    let mut any = false;
    let mut total = 0;
    for frame in pointed {
        let calls: Vec<&HeadCall> = frame.iter().flatten().collect();
        any |= !calls.is_empty();
        let cells = calls.first().map_or(0, |c| c.covered.len());
        total += (0..cells)
            .map(|i| calls.iter().filter(|c| c.covered[i]).count())
            .max()
            .unwrap_or(0);
    }
    any.then_some(total)
}

/// Whether `end` lies strictly nearer `targets[k]` than every other target.
fn strictly_nearest(targets: &[(f64, f64)], k: usize, end: (f64, f64)) -> bool {
    let d = |t: (f64, f64)| (t.0 - end.0).hypot(t.1 - end.1);
    let named = d(targets[k]);
    targets
        .iter()
        .enumerate()
        .all(|(j, &t)| j == k || d(t) > named)
}

/// Relational prompts followed per kind, in [`lelan_data::relation::RelationKind::ALL`]'s
/// order: `end_points_m` as for [`grounding_score`], `blind_m[f]` frame `f`'s noun-alone end
/// point. Prompts that name no relation are not counted.
pub fn relation_tallies(
    frames: &[GroundingFrame],
    end_points_m: &[Vec<(f64, f64)>],
    blind_m: &[(f64, f64)],
) -> Result<[RelationTally; 3], String> {
    use lelan_data::relation::RelationKind;
    grounding_score(frames, end_points_m)?;
    if blind_m.len() != frames.len() {
        return Err(format!(
            "{} frames but {} noun-alone end points",
            frames.len(),
            blind_m.len()
        ));
    }
    let mut tallies = [RelationTally::default(); 3];
    for ((f, ends), &blind) in frames.iter().zip(end_points_m).zip(blind_m) {
        for (k, (prompt, &end)) in f.prompts.iter().zip(ends).enumerate() {
            let Some(kind) = RelationKind::of(prompt) else {
                continue;
            };
            let i = kind.index();
            tallies[i].prompts += 1;
            tallies[i].followed += strictly_nearest(&f.targets_m, k, end) as usize;
            tallies[i].blind_followed += strictly_nearest(&f.targets_m, k, blind) as usize;
        }
    }
    Ok(tallies)
}

/// The frames of `frames` that qualify (module docs), at most `config.max_frames` of them spread
/// evenly, in order. `image_px` is the stored side whose columns are the front view.
pub fn grounding_frames(
    frames: &[&Frame],
    image_px: usize,
    config: &GroundingConfig,
) -> Vec<GroundingFrame> {
    let qualifying: Vec<GroundingFrame> = frames
        .iter()
        .enumerate()
        .filter_map(|(fi, f)| qualify(fi, f, image_px, config))
        .collect();
    let n = qualifying.len();
    let keep = config.max_frames.min(n);
    (0..keep)
        .map(|i| qualifying[i * n / keep].clone())
        .collect()
}

fn qualify(
    frame: usize,
    f: &Frame,
    image_px: usize,
    config: &GroundingConfig,
) -> Option<GroundingFrame> {
    let mut g = GroundingFrame {
        frame,
        objects: Vec::new(),
        prompts: Vec::new(),
        targets_m: Vec::new(),
    };
    let usable = |o: &lelan_data::format::official::OfficialObject| {
        let [x, _, z] = o.pose_median;
        o.obj_detect && o.bbox[3] <= image_px as f64 && x.hypot(z) < config.max_distance_m
    };
    if config.relational {
        // The first noun with two or more usable objects, each singled out by a relation.
        fn noun(o: &lelan_data::format::official::OfficialObject) -> Option<&str> {
            o.description
                .as_deref()
                .map(lelan_data::label::instruct::noun_of)
        }
        let group = f.objects.iter().filter_map(noun).find(|n| {
            let members: Vec<usize> = (0..f.objects.len())
                .filter(|&i| noun(&f.objects[i]) == Some(n) && usable(&f.objects[i]))
                .collect();
            members.len() >= 2
                && f.objects.iter().filter(|o| noun(o) == Some(n)).count() == members.len()
        })?;
        for (oi, o) in f.objects.iter().enumerate() {
            if noun(o) != Some(group) {
                continue;
            }
            let relations = lelan_data::relation::relations(&f.objects, oi, image_px as f64, false);
            let first = relations.first()?;
            let [x, _, z] = o.pose_median;
            g.objects.push(oi);
            g.prompts
                .push(lelan_data::label::instruct::TEMPLATES[0].replacen("{}", first, 1));
            g.targets_m.push((x, z));
        }
    } else {
        for (oi, o) in f.objects.iter().enumerate() {
            let [x, _, z] = o.pose_median;
            let prompt = o.prompt.iter().flatten().next();
            let Some(prompt) = prompt else { continue };
            if !usable(o) {
                continue;
            }
            let prompt = match (config.wordings.len(), &o.description) {
                (0, _) => prompt.clone(),
                (n, Some(d)) => config.wordings[(frame + g.objects.len()) % n].replacen("{}", d, 1),
                (_, None) => continue,
            };
            g.objects.push(oi);
            g.prompts.push(prompt);
            g.targets_m.push((x, z));
        }
    }
    let n = g.objects.len();
    if n < 2 {
        return None;
    }
    for i in 0..n {
        for j in 0..i {
            let (a, b) = (g.targets_m[i], g.targets_m[j]);
            let gap = (a.0.atan2(a.1) - b.0.atan2(b.1)).abs();
            if gap < config.min_bearing_gap_rad || g.prompts[i] == g.prompts[j] {
                return None;
            }
        }
    }
    Some(g)
}

/// Scores predicted end points: `end_points_m[f][k]` is the end point for frame `f`'s prompt
/// `k`. A frame whose count of end points differs from its candidates' is an error.
pub fn grounding_score(
    frames: &[GroundingFrame],
    end_points_m: &[Vec<(f64, f64)>],
) -> Result<GroundingStats, String> {
    if frames.len() != end_points_m.len() {
        return Err(format!(
            "{} frames but end points for {}",
            frames.len(),
            end_points_m.len()
        ));
    }
    let mut stats = GroundingStats::default();
    for (f, ends) in frames.iter().zip(end_points_m) {
        if ends.len() != f.targets_m.len() {
            return Err(format!(
                "frame {}: {} candidates but {} end points",
                f.frame,
                f.targets_m.len(),
                ends.len()
            ));
        }
        stats.frames += 1;
        stats.prompts += ends.len();
        for (k, &e) in ends.iter().enumerate() {
            stats.followed += strictly_nearest(&f.targets_m, k, e) as usize;
        }
    }
    Ok(stats)
}

impl Trainer {
    /// The grounding metric (module docs) of the policy being trained on `sampler`'s frames,
    /// in batches of the trainer's batch size, without touching the weights. No qualifying
    /// frame gives zero counts (rate and chance NaN).
    pub fn grounding(
        &self,
        sampler: &Sampler<'_>,
        config: &GroundingConfig,
    ) -> Result<GroundingStats, Box<dyn std::error::Error + Send + Sync>> {
        let frames = grounding_frames(sampler.frames(), sampler.config.image_px, config);
        let (per_frame, pointed) = self.grounding_end_points(sampler, &frames)?;
        let mut stats = grounding_score(&frames, &per_frame)?;
        stats.pointed = count_pointed(&frames, &pointed, |_| true);
        stats.pointed_blind = blind_pointing_bound(&pointed);
        Ok(stats)
    }

    /// The relational grounding metric (`config.relational` is taken as set), and its tally
    /// per kind of relation against the noun-alone reference ([`relation_tallies`]).
    pub fn relational_grounding(
        &self,
        sampler: &Sampler<'_>,
        config: &GroundingConfig,
    ) -> Result<(GroundingStats, [RelationTally; 3]), Box<dyn std::error::Error + Send + Sync>>
    {
        let config = GroundingConfig {
            relational: true,
            ..config.clone()
        };
        let frames = grounding_frames(sampler.frames(), sampler.config.image_px, &config);
        let (per_frame, pointed) = self.grounding_end_points(sampler, &frames)?;
        // The noun alone, on the frame's first candidate (the noun its candidates share).
        let blind: Vec<GroundingFrame> = frames
            .iter()
            .map(|f| {
                let noun = sampler.frames()[f.frame].objects[f.objects[0]]
                    .description
                    .as_deref()
                    .map(lelan_data::label::instruct::noun_of)
                    .ok_or("a relational candidate without a description")?;
                Ok(GroundingFrame {
                    frame: f.frame,
                    objects: vec![f.objects[0]],
                    prompts: vec![
                        lelan_data::label::instruct::TEMPLATES[0].replacen("{}", noun, 1),
                    ],
                    targets_m: vec![f.targets_m[0]],
                })
            })
            .collect::<Result<_, &str>>()?;
        let blind: Vec<(f64, f64)> = self
            .grounding_end_points(sampler, &blind)?
            .0
            .into_iter()
            .map(|e| e[0])
            .collect();
        let mut stats = grounding_score(&frames, &per_frame)?;
        stats.pointed = count_pointed(&frames, &pointed, |_| true);
        stats.pointed_blind = blind_pointing_bound(&pointed);
        let mut tallies = relation_tallies(&frames, &per_frame, &blind)?;
        for kind in lelan_data::relation::RelationKind::ALL {
            tallies[kind.index()].pointed = count_pointed(&frames, &pointed, |p| {
                lelan_data::relation::RelationKind::of(p) == Some(kind)
            });
        }
        Ok((stats, tallies))
    }

    /// The predicted end point of each candidate's prompt of each frame, the image as stored,
    /// and whether the grounding head points at the candidate (`None` without a head).
    fn grounding_end_points(
        &self,
        sampler: &Sampler<'_>,
        frames: &[GroundingFrame],
    ) -> Result<(EndPoints, Pointed), Box<dyn std::error::Error + Send + Sync>> {
        let mut draws = Vec::new();
        for f in frames {
            for (&o, p) in f.objects.iter().zip(&f.prompts) {
                draws.push(sampler.fixed_draw(f.frame, o, p).ok_or("frame index")?);
            }
        }
        let mut ends = Vec::with_capacity(draws.len());
        let mut pointed = Vec::with_capacity(draws.len());
        // Without autodiff: kept for a backward, the activations of a thousand frames' prompts
        // came to tens of gigabytes.
        let policy = self.model.policy.valid();
        for chunk in draws.chunks(self.config.batch_size.max(1)) {
            let (input, batch) = self.input_of(sampler, chunk)?;
            let out = crate::trainer::forward_without_autodiff(&policy, input);
            match crate::trainer::grounding_of(&out, batch.target_box) {
                Some((_, target)) => {
                    let [_, cells] = target.dims();
                    let covered = target
                        .clone()
                        .into_data()
                        .convert::<f32>()
                        .try_to_vec::<f32>()
                        .map_err(|e| format!("{e:?}"))?;
                    let hits =
                        lelan_model::pointing(out.grounding.clone().ok_or("logits")?, target);
                    pointed.extend(hits.into_iter().zip(covered.chunks_exact(cells)).map(
                        |(hit, row)| {
                            hit.map(|hit| HeadCall {
                                hit,
                                covered: row.iter().map(|&v| v > 0.0).collect(),
                            })
                        },
                    ));
                }
                None => pointed.extend(std::iter::repeat_n(None, chunk.len())),
            }
            let end = out.trajectory.final_position().into_data().convert::<f64>();
            let end = end.as_slice::<f64>().map_err(|e| format!("{e:?}"))?;
            ends.extend(end.chunks_exact(2).map(|p| (p[0], p[1])));
        }
        let (mut it, mut hits) = (ends.into_iter(), pointed.into_iter());
        Ok(frames
            .iter()
            .map(|f| {
                let n = f.objects.len();
                (
                    it.by_ref().take(n).collect(),
                    hits.by_ref().take(n).collect(),
                )
            })
            .unzip())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lelan_data::format::official::OfficialObject;
    use lelan_data::relation::RelationKind;

    fn object(x: f64, z: f64, prompt: &str) -> OfficialObject {
        OfficialObject {
            bbox: [10.0, 50.0, 10.0, 60.0],
            obj_detect: true,
            pose_median: [x, 0.2, z],
            prompt: vec![None, Some(prompt.into())],
            teacher: None,
            obstacles_m: Vec::new(),
            description: None,
        }
    }

    fn frame(objects: Vec<OfficialObject>) -> Frame {
        Frame {
            sequence: "s".into(),
            index: 0,
            image: "unused.jpg".into(),
            objects,
        }
    }

    #[test]
    fn wordings_ask_each_object_by_its_description_in_turn() {
        let mut a = object(-1.0, 3.0, "go to the red chair");
        let mut b = object(1.0, 3.0, "go to the blue box");
        a.description = Some("red chair".into());
        b.description = Some("blue box".into());
        let f = frame(vec![a, b]);
        let c = GroundingConfig {
            wordings: vec!["head to the {}", "drive to the {}", "take me to the {}"],
            ..GroundingConfig::default()
        };
        let got = grounding_frames(&[&f, &f], 224, &c);
        assert_eq!(
            got[0].prompts,
            ["head to the red chair", "drive to the blue box"]
        );
        assert_eq!(
            got[1].prompts,
            ["drive to the red chair", "take me to the blue box"]
        );
        // An object without a description is no candidate: one left, no frame.
        let mut bare = f.clone();
        bare.objects[1].description = None;
        assert!(grounding_frames(&[&bare], 224, &c).is_empty());
    }

    #[test]
    fn frames_qualify_only_when_the_prompt_decides() {
        let c = GroundingConfig::default();
        let two = frame(vec![
            object(-1.0, 3.0, "go to a"),
            object(1.0, 3.0, "go to b"),
        ]);
        let one = frame(vec![object(-1.0, 3.0, "go to a")]);
        // atan(0.1/3) − atan(−0.1/3) = 0.0666 rad < 0.15.
        let close = frame(vec![
            object(-0.1, 3.0, "go to a"),
            object(0.1, 3.0, "go to b"),
        ]);
        let same = frame(vec![
            object(-1.0, 3.0, "go to a"),
            object(1.0, 3.0, "go to a"),
        ]);
        let mut far = two.clone();
        far.objects[1].pose_median = [4.0, 0.2, 3.0]; // 5 m away: dropped, one left
        let mut behind_edge = two.clone();
        behind_edge.objects[0].bbox[3] = 300.0; // outside the 224-px front view
        let mut three = two.clone();
        three.objects.push(object(0.0, 4.0, "go to c"));
        three.objects[2].obj_detect = false; // not detected: not a candidate, frame still in
        let all = [&one, &close, &same, &far, &behind_edge, &two, &three];
        let got = grounding_frames(&all, 224, &c);
        assert_eq!(got.iter().map(|g| g.frame).collect::<Vec<_>>(), vec![5, 6]);
        assert_eq!(got[0].objects, vec![0, 1]);
        assert_eq!(got[0].prompts, vec!["go to a", "go to b"]);
        assert_eq!(got[0].targets_m, vec![(-1.0, 3.0), (1.0, 3.0)]);
        assert_eq!(got[1].objects, vec![0, 1]);
        // At most max_frames, spread evenly: 10 qualifying, 4 kept → 0, 2, 5, 7.
        let ten: Vec<&Frame> = std::iter::repeat_n(&two, 10).collect();
        let c4 = GroundingConfig { max_frames: 4, ..c };
        let kept: Vec<usize> = grounding_frames(&ten, 224, &c4)
            .iter()
            .map(|g| g.frame)
            .collect();
        assert_eq!(kept, vec![0, 2, 5, 7]);
    }

    #[test]
    fn relational_frames_ask_each_object_of_a_noun_by_its_relation() {
        let c = GroundingConfig {
            relational: true,
            ..GroundingConfig::default()
        };
        let described = |x: f64, z: f64, d: &str| OfficialObject {
            description: Some(d.into()),
            ..object(x, z, &format!("go to the {d}"))
        };
        // Two chairs 3 m ahead, 2 m apart, and a lamp: left and right tell the chairs apart.
        let chairs = frame(vec![
            described(1.0, 3.0, "red chair"),
            described(3.0, 9.0, "white lamp"),
            described(-1.0, 3.0, "blue chair"),
        ]);
        // One chair: no relation is needed; two chairs side by side in range: none holds.
        let lone = frame(vec![
            described(1.0, 3.0, "red chair"),
            described(-1.0, 3.0, "lamp"),
        ]);
        let level = frame(vec![
            described(0.05, 3.0, "red chair"),
            described(-0.05, 3.0, "blue chair"),
        ]);
        let got = grounding_frames(&[&lone, &level, &chairs], 224, &c);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].frame, 2);
        assert_eq!(got[0].objects, vec![0, 2]);
        assert_eq!(
            got[0].prompts,
            vec![
                "go to the chair on the right",
                "go to the chair on the left"
            ]
        );
        assert_eq!(got[0].targets_m, vec![(1.0, 3.0), (-1.0, 3.0)]);
    }

    #[test]
    fn an_oracle_follows_every_prompt_and_a_prompt_blind_policy_at_most_one_per_frame() {
        let f = |targets: Vec<(f64, f64)>| GroundingFrame {
            frame: 0,
            objects: (0..targets.len()).collect(),
            prompts: (0..targets.len()).map(|k| format!("p{k}")).collect(),
            targets_m: targets,
        };
        let frames = vec![
            f(vec![(-1.0, 3.0), (1.0, 3.0)]),
            f(vec![(-2.0, 2.0), (0.0, 4.0), (2.0, 2.0)]),
        ];
        let oracle: Vec<Vec<(f64, f64)>> = frames.iter().map(|f| f.targets_m.clone()).collect();
        let s = grounding_score(&frames, &oracle).expect("fits");
        assert_eq!((s.frames, s.prompts, s.followed), (2, 5, 5));
        assert_eq!(s.rate(), 1.0);
        assert_eq!(s.chance(), 0.4);
        // One end point per frame, whatever the prompt: frame 0's (−0.5, 3) is nearest
        // candidate 0; frame 1's (0, 0) is 2.83 m from both side candidates and 4 m from the
        // middle one, a tie: no prompt followed there.
        let blind = vec![vec![(-0.5, 3.0); 2], vec![(0.0, 0.0); 3]];
        let s = grounding_score(&frames, &blind).expect("fits");
        assert_eq!(s.followed, 1);
        // Each prompt's end point nearer its own object than the others, though short of it.
        let half = vec![
            vec![(-0.2, 3.0), (0.2, 3.0)],
            vec![(-1.5, 2.2), (0.0, 3.5), (1.5, 2.2)],
        ];
        assert_eq!(grounding_score(&frames, &half).expect("fits").followed, 5);
        // Each prompt sent to another candidate: none followed.
        let swapped = vec![
            vec![(1.0, 3.0), (-1.0, 3.0)],
            vec![(2.0, 2.0), (-2.0, 2.0), (-2.0, 2.0)],
        ];
        assert_eq!(
            grounding_score(&frames, &swapped).expect("fits").followed,
            0
        );
        // Per kind of relation: frame 0 asks by side, frame 1 by an anchor, by nearness and
        // by something that is no relation. The oracle follows the three relational prompts;
        // the noun-alone end points are frame 0's (−0.5, 3), nearest its first candidate, and
        // frame 1's (0, 3.9), nearest its middle one.
        let mut asked = frames.clone();
        asked[0].prompts = vec![
            "go to the chair on the left".into(),
            "go to the chair on the right".into(),
        ];
        asked[1].prompts = vec![
            "go to the cup next to the red kettle".into(),
            "approach the nearest cup".into(),
            "go to the cup".into(),
        ];
        let t = relation_tallies(&asked, &oracle, &[(-0.5, 3.0), (0.0, 3.9)]).expect("fits");
        // A head deaf to the prompt: per frame the most boxes sharing a cell.
        let call = |hit, cells: &[usize]| {
            Some(HeadCall {
                hit,
                covered: (0..4).map(|i| cells.contains(&i)).collect(),
            })
        };
        let pointed: Pointed = vec![
            // Two boxes sharing cell 1, a third apart: 2.
            vec![call(true, &[0, 1]), call(false, &[1, 2]), call(true, &[3])],
            // Disjoint boxes and one without area: 1.
            vec![call(true, &[0]), None, call(true, &[2])],
        ];
        assert_eq!(blind_pointing_bound(&pointed), Some(3));
        assert_eq!(blind_pointing_bound(&vec![vec![None, None]]), None);
        // Hits counted over the prompts a filter keeps; a kind with no head call is None.
        let pointed: Pointed = vec![
            vec![call(true, &[0]), call(false, &[1])],
            vec![call(true, &[2]), None, call(true, &[3])],
        ];
        let kind = |k| move |p: &str| RelationKind::of(p) == Some(k);
        assert_eq!(count_pointed(&asked, &pointed, |_| true), Some(3));
        assert_eq!(
            count_pointed(&asked, &pointed, kind(RelationKind::Side)),
            Some(1)
        );
        assert_eq!(
            count_pointed(&asked, &pointed, kind(RelationKind::NextTo)),
            Some(1)
        );
        assert_eq!(
            count_pointed(&asked, &pointed, kind(RelationKind::Nearest)),
            None
        );
        let headless: Pointed = vec![vec![None, None], vec![None, None, None]];
        assert_eq!(count_pointed(&asked, &headless, |_| true), None);
        let tally = |prompts, followed, blind_followed| RelationTally {
            prompts,
            followed,
            blind_followed,
            pointed: None,
        };
        assert_eq!(t, [tally(1, 1, 0), tally(1, 1, 1), tally(2, 2, 1)]);
        let err = relation_tallies(&asked, &oracle, &[(0.0, 0.0)]).expect_err("count");
        assert!(err.contains("2 frames but 1 noun-alone"), "{err}");
        let err = grounding_score(&frames, &oracle[..1]).expect_err("count");
        assert!(err.contains("2 frames but end points for 1"), "{err}");
        let err =
            grounding_score(&frames, &[vec![(0.0, 0.0)], oracle[1].clone()]).expect_err("count");
        assert!(
            err.contains("frame 0: 2 candidates but 1 end points"),
            "{err}"
        );
    }
}
