//! Relational prompts from a frame's own labels: "go to the chair next to the black
//! suitcase", "go to the nearest chair", "go to the chair on the left" — what names one of
//! several objects of a kind that colours alone may not tell apart.
//!
//! The labeling pipeline describes each object by itself ("white and grey chair"), so when a
//! frame holds two chairs, the colour-free prompt "go to the chair" points at either. A
//! relation is read off the labels of the same frame: the descriptions and masked-depth poses
//! of the other objects. Nothing else is used, so it stays a label of the frame, and the
//! sampler can make it at draw time, mirrored with the image ([`crate::batch`]).
//!
//! Rules, ground plane `(x right, z forward)` of the camera, between pose medians:
//! - *next to*: another kind of object within [`ANCHOR_RANGE_M`] of the target whose
//!   description is unique in the frame, and every peer (same noun) at least
//!   [`RELATION_MARGIN_M`] farther from it than the target;
//! - *nearest*: the target nearer the camera than every peer by [`RELATION_MARGIN_M`];
//! - *on the left / right*: the target within [`SIDE_BEARING_RAD`] of straight ahead and
//!   every peer at least [`BEARING_MARGIN_RAD`] to its right (left).

use crate::format::official::OfficialObject;
use crate::label::instruct::noun_of;

/// An anchor this near the target can name it, metres.
pub const ANCHOR_RANGE_M: f64 = 1.5;
/// How much nearer (to the anchor or the camera) the target must be than every peer, metres.
pub const RELATION_MARGIN_M: f64 = 0.75;
/// Left and right are said of targets within this bearing of straight ahead, radians.
pub const SIDE_BEARING_RAD: f64 = 0.6;
/// How far every peer must lie to the other side, radians.
pub const BEARING_MARGIN_RAD: f64 = 0.2;

/// Which relation a description of [`relations`] names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RelationKind {
    /// "… next to / beside / near the black suitcase".
    NextTo,
    /// "nearest / closest …".
    Nearest,
    /// "… on the left / right".
    Side,
}

impl RelationKind {
    /// Every kind, in the order [`relations`] lists them.
    pub const ALL: [RelationKind; 3] = [Self::NextTo, Self::Nearest, Self::Side];

    /// The kind of relation `text` (a description of [`relations`], or a prompt made from
    /// one) names; `None` when it names none of them.
    pub fn of(text: &str) -> Option<Self> {
        let t = text.trim();
        // " on the left" ends a description, not every template ("… that is in this room"):
        // the words, then the end or a space.
        let side = |w: &str| {
            t.match_indices(w)
                .any(|(i, _)| matches!(t[i + w.len()..].chars().next(), None | Some(' ')))
        };
        if side(" on the left") || side(" on the right") {
            Some(Self::Side)
        } else if [" next to the ", " beside the ", " near the "]
            .iter()
            .any(|w| t.contains(w))
        {
            Some(Self::NextTo)
        } else if t.starts_with("nearest ")
            || t.starts_with("closest ")
            || t.contains(" nearest ")
            || t.contains(" closest ")
        {
            Some(Self::Nearest)
        } else {
            None
        }
    }

    /// Its place in [`RelationKind::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Its words, for tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::NextTo => "next to",
            Self::Nearest => "nearest",
            Self::Side => "left / right",
        }
    }
}

/// The relational descriptions of object `target` of `objects` ("chair next to the black
/// suitcase", "nearest chair", "chair on the left"); empty when it has no peer (no other
/// object with its noun), has no description, or no relation holds by a clear margin.
/// Only detected objects whose box ends within the first `front_px` columns (the view the
/// policy sees) count as peers and anchors. `mirrored`: the image is flipped, so x is
/// negated and left and right swap with it.
pub fn relations(
    objects: &[OfficialObject],
    target: usize,
    front_px: f64,
    mirrored: bool,
) -> Vec<String> {
    let ground = |o: &OfficialObject| {
        let [x, _, z] = o.pose_median;
        (if mirrored { -x } else { x }, z)
    };
    let Some(t) = objects.get(target) else {
        return Vec::new();
    };
    let Some(description) = t.description.as_deref() else {
        return Vec::new();
    };
    let noun = noun_of(description);
    let described: Vec<(usize, &str)> = objects
        .iter()
        .enumerate()
        .filter(|(i, o)| *i != target && o.obj_detect && o.bbox[3] <= front_px)
        .filter_map(|(i, o)| o.description.as_deref().map(|d| (i, d)))
        .collect();
    let peers: Vec<(f64, f64)> = described
        .iter()
        .filter(|(_, d)| noun_of(d) == noun)
        .map(|&(i, _)| ground(&objects[i]))
        .collect();
    if peers.is_empty() {
        return Vec::new();
    }
    let (tx, tz) = ground(t);
    let gap = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).hypot(a.1 - b.1);
    let mut out = Vec::new();
    let anchor = described
        .iter()
        .filter(|(_, d)| noun_of(d) != noun)
        .filter(|(_, d)| described.iter().filter(|(_, e)| e == d).count() == 1 && *d != description)
        .map(|&(i, d)| (gap(ground(&objects[i]), (tx, tz)), ground(&objects[i]), d))
        .filter(|(g, a, _)| {
            *g < ANCHOR_RANGE_M && peers.iter().all(|p| gap(*a, *p) > g + RELATION_MARGIN_M)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0));
    if let Some((_, _, a)) = anchor {
        for word in ["next to", "beside", "near"] {
            out.push(format!("{noun} {word} the {a}"));
        }
    }
    let range = |p: (f64, f64)| p.0.hypot(p.1);
    if peers
        .iter()
        .all(|p| range(*p) > range((tx, tz)) + RELATION_MARGIN_M)
    {
        out.push(format!("nearest {noun}"));
        out.push(format!("closest {noun}"));
    }
    // Bearing to the left of straight ahead, radians.
    let bearing = |p: (f64, f64)| (-p.0).atan2(p.1);
    let b = bearing((tx, tz));
    if b.abs() < SIDE_BEARING_RAD {
        if peers.iter().all(|p| bearing(*p) < b - BEARING_MARGIN_RAD) {
            out.push(format!("{noun} on the left"));
        } else if peers.iter().all(|p| bearing(*p) > b + BEARING_MARGIN_RAD) {
            out.push(format!("{noun} on the right"));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn object(description: &str, x: f64, z: f64) -> OfficialObject {
        OfficialObject {
            bbox: [0.0, 10.0, 0.0, 10.0],
            obj_detect: true,
            pose_median: [x, 0.2, z],
            prompt: vec![Some(format!("go to the {description}"))],
            teacher: None,
            obstacles_m: Vec::new(),
            description: Some(description.into()),
        }
    }

    #[test]
    fn each_description_and_prompt_names_its_kind() {
        let objects = vec![
            object("red chair", -0.5, 2.0),
            object("blue chair", 0.5, 4.0),
            object("black suitcase", -1.2, 2.3),
        ];
        let all = relations(&objects, 0, 224.0, false);
        let kinds: Vec<_> = all.iter().map(|d| RelationKind::of(d)).collect();
        assert_eq!(
            all,
            [
                "chair next to the black suitcase",
                "chair beside the black suitcase",
                "chair near the black suitcase",
                "nearest chair",
                "closest chair",
                "chair on the left",
            ]
        );
        use RelationKind::*;
        let want = [NextTo, NextTo, NextTo, Nearest, Nearest, Side].map(Some);
        assert_eq!(kinds, want);
        let prompt = crate::label::instruct::TEMPLATES[5].replacen("{}", "closest chair", 1);
        assert_eq!(RelationKind::of(&prompt), Some(Nearest));
        for t in crate::label::instruct::TEMPLATES {
            for (d, kind) in all.iter().zip(want) {
                assert_eq!(RelationKind::of(&t.replacen("{}", d, 1)), kind, "{t} {d}");
            }
        }
        assert_eq!(RelationKind::of("go to the white and grey chair"), None);
        // A side only as whole words.
        assert_eq!(
            RelationKind::of("go to the chair on the leftmost shelf"),
            None
        );
        for (i, k) in RelationKind::ALL.into_iter().enumerate() {
            assert_eq!(k.index(), i);
        }
    }

    #[test]
    fn relations_name_the_target_among_its_peers_and_mirror_with_the_image() {
        // Two chairs 2 m ahead, 1 m apart; a suitcase beside the left one; a lamp far away.
        let objects = vec![
            object("red chair", -0.5, 2.0),
            object("blue chair", 0.5, 2.0),
            object("black suitcase", -1.2, 2.3),
            object("white lamp", 3.0, 6.0),
        ];
        let left = relations(&objects, 0, 224.0, false);
        assert!(
            left.contains(&"chair next to the black suitcase".to_string()),
            "{left:?}"
        );
        assert!(left.contains(&"chair on the left".to_string()), "{left:?}");
        assert!(
            !left.iter().any(|r| r.starts_with("nearest")),
            "equal ranges: {left:?}"
        );
        let right = relations(&objects, 1, 224.0, false);
        assert_eq!(
            right,
            vec!["chair on the right".to_string()],
            "the suitcase is 1.7 m away"
        );
        // Mirrored, the left chair is on the right.
        assert!(relations(&objects, 0, 224.0, true).contains(&"chair on the right".to_string()));
        // A lone kind has no relation; nor has an object without a description.
        assert!(relations(&objects, 2, 224.0, false).is_empty());
        let mut blind = objects.clone();
        blind[0].description = None;
        assert!(relations(&blind, 0, 224.0, false).is_empty());
        assert_eq!(
            relations(&blind, 1, 224.0, false),
            Vec::<String>::new(),
            "no peer left"
        );
        // Nor counts a peer outside the front view.
        let mut unseen = objects.clone();
        unseen[1].bbox[3] = 300.0;
        assert!(relations(&unseen, 0, 224.0, false).is_empty());
    }

    #[test]
    fn nearest_needs_a_clear_margin() {
        let near = vec![object("red chair", 0.0, 1.0), object("red chair", 0.3, 1.7)];
        assert!(
            relations(&near, 0, 224.0, false).is_empty(),
            "0.73 m nearer: not clear"
        );
        let far = vec![object("red chair", 0.0, 1.0), object("red chair", 0.0, 1.8)];
        assert_eq!(
            relations(&far, 0, 224.0, false),
            vec!["nearest chair".to_string(), "closest chair".to_string()]
        );
        assert!(relations(&far, 1, 224.0, false).is_empty());
    }
}
