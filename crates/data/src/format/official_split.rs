//! Train/test splits of the five released LeLaN datasets (reference §13.3), as coded.
//!
//! One deliberate difference: the official code takes sequence folders in `os.walk` order,
//! which is file-system dependent; we sort them, so a split is the same on every machine.

use std::collections::BTreeMap;
use std::path::Path;

use super::official::Frame;

/// The released datasets, by their config key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OfficialDataset {
    /// `go_stanford4`: flat `image/`, `pickle/` folders.
    GoStanford4,
    /// `sacson`: `<seq>/<subseq>/{image,pickle}`.
    Sacson,
    /// `go_stanford2`: `<seq>/{image,pickle}`.
    GoStanford2,
    /// `humanw`: human-walking sequences.
    HumanWalk,
    /// `youtube`: YouTube videos at 2 fps.
    Youtube,
}

/// Which half of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// Training frames.
    Train,
    /// Held-out frames.
    Test,
}

/// Human-walking sequences held out by the official code.
pub const HUMANW_TEST: [&str; 12] = [
    "R0010096", "R0010098", "R0010121", "R0010118", "R0010133", "R0010145", "R0010156", "R0010166",
    "R0010175", "R0010180", "R0010188", "R0010197",
];
/// YouTube videos held out by the official code.
pub const YOUTUBE_TEST: [&str; 11] = [
    "home_10", "home_12", "austra_1", "spain_1", "singa_1", "spain_3", "spain_5", "rosia_2",
    "home_33", "poland_1", "uk_5",
];

impl OfficialDataset {
    /// The dataset of a config key (`go_stanford4`, `sacson`, `go_stanford2`, `humanw`, `youtube`).
    pub fn from_key(key: &str) -> Option<Self> {
        Some(match key {
            "go_stanford4" => Self::GoStanford4,
            "sacson" => Self::Sacson,
            "go_stanford2" => Self::GoStanford2,
            "humanw" => Self::HumanWalk,
            "youtube" => Self::Youtube,
            _ => return None,
        })
    }

    /// Vertical and horizontal crop fractions of the augmentation (reference §13.4 step 6).
    pub fn crop_fractions(self) -> (f64, f64) {
        match self {
            Self::Youtube => (0.05, 0.05),
            _ => (0.2, 0.1),
        }
    }
}

fn entries(dir: &Path) -> usize {
    std::fs::read_dir(dir).map(|d| d.count()).unwrap_or(0)
}

/// The frames of `split`, following the official rules for `dataset`. `root` is the dataset
/// folder `frames` were scanned from (some rules count the files of its folders).
pub fn split_frames<'a>(
    dataset: OfficialDataset,
    root: &Path,
    frames: &'a [Frame],
    split: Split,
) -> Vec<&'a Frame> {
    let test = split == Split::Test;
    // Top-level sequence of a frame (`seq` of `seq/subseq` for SACSoN).
    let top = |f: &Frame| {
        f.sequence
            .split(['/', '\\'])
            .next()
            .unwrap_or("")
            .to_owned()
    };
    match dataset {
        OfficialDataset::GoStanford4 => {
            // count = entries of the image folder; usable n < count − 5 − 3; test from 0.9·count.
            let count = entries(&root.join("image"));
            let thres = (0.9 * count as f64) as usize;
            let limit = count.saturating_sub(8);
            frames
                .iter()
                .filter(|f| f.index < limit && ((f.index >= thres) == test))
                .collect()
        }
        OfficialDataset::Sacson | OfficialDataset::GoStanford2 => {
            let mut seqs: Vec<String> = frames.iter().map(top).collect();
            seqs.sort();
            seqs.dedup();
            let num_test = match dataset {
                OfficialDataset::Sacson => usize::from(!seqs.is_empty()),
                _ => (0.1 * seqs.len() as f64) as usize,
            };
            let test_seqs = &seqs[seqs.len() - num_test..];
            // Frames 0 … n_files − 4 of each (sub)sequence, n_files the pickle folder's entries.
            let mut n_files: BTreeMap<&str, usize> = BTreeMap::new();
            for f in frames {
                n_files
                    .entry(f.sequence.as_str())
                    .or_insert_with(|| entries(&root.join(&f.sequence).join("pickle")));
            }
            frames
                .iter()
                .filter(|f| {
                    test_seqs.contains(&top(f)) == test
                        && f.index + 4 <= n_files[f.sequence.as_str()]
                })
                .collect()
        }
        OfficialDataset::HumanWalk => frames
            .iter()
            .filter(|f| HUMANW_TEST.contains(&top(f).as_str()) == test)
            .collect(),
        OfficialDataset::Youtube => frames
            .iter()
            .filter(|f| YOUTUBE_TEST.contains(&top(f).as_str()) == test)
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn frame(sequence: &str, index: usize) -> Frame {
        Frame {
            sequence: sequence.into(),
            index,
            image: PathBuf::new(),
            objects: Vec::new(),
        }
    }

    #[test]
    fn named_test_sets_and_sequence_counts() {
        let root = Path::new("/nonexistent");
        let frames = vec![
            frame("R0010096", 0),
            frame("R0010097", 0),
            frame("home_10", 3),
            frame("home_11", 1),
        ];
        let ids = |v: Vec<&Frame>| v.iter().map(|f| f.sequence.clone()).collect::<Vec<_>>();
        assert_eq!(
            ids(split_frames(
                OfficialDataset::HumanWalk,
                root,
                &frames,
                Split::Test
            )),
            ["R0010096"]
        );
        assert_eq!(
            ids(split_frames(
                OfficialDataset::Youtube,
                root,
                &frames,
                Split::Test
            )),
            ["home_10"]
        );
        assert_eq!(
            split_frames(OfficialDataset::Youtube, root, &frames, Split::Train).len(),
            3
        );
        assert_eq!(
            OfficialDataset::from_key("sacson"),
            Some(OfficialDataset::Sacson)
        );
        assert_eq!(OfficialDataset::Youtube.crop_fractions(), (0.05, 0.05));
    }
}
