//! Scores over episodes, grouped as the paper's tables: success (with a 95 % Wilson
//! interval), collision rate, wrong-object rate, SPL, time to goal and how the episodes
//! ended; two methods on the same episodes paired up (McNemar's exact test); JSON and
//! Markdown.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::episode::{Ending, EpisodeResult, EpisodeSpec, WRONG_OBJECT_RADIUS_M};

/// One row of a score table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoreRow {
    /// What the row covers ("total", "last_mile / noisy", "obstacle", …).
    pub group: String,
    /// Episodes in the group.
    pub episodes: usize,
    /// Fraction that succeeded.
    pub success: f64,
    /// 95 % Wilson interval of `success`.
    pub success_ci95: [f64; 2],
    /// Fraction that ended touching something.
    pub collision: f64,
    /// Fraction that failed near another object.
    pub wrong_object: f64,
    /// Mean success weighted by path length.
    pub spl: f64,
    /// Mean time to goal over successes, seconds.
    pub time_to_goal_s: Option<f64>,
    /// Episodes per [`Ending`] (every ending listed, zeros included; they sum to `episodes`).
    pub endings: BTreeMap<Ending, usize>,
    /// Failed episodes whose body came within [`WRONG_OBJECT_RADIUS_M`] of the target on the
    /// way: it passed its target by.
    pub near_misses: usize,
}

/// The 95 % Wilson score interval of `k` successes in `n` trials.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (z, n, p) = (1.959_964f64, n as f64, k as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// The row for `results`, labelled `group`.
pub fn score(group: &str, results: &[&EpisodeResult]) -> ScoreRow {
    let n = results.len();
    let frac = |f: &dyn Fn(&EpisodeResult) -> bool| {
        if n == 0 {
            0.0
        } else {
            results.iter().filter(|r| f(r)).count() as f64 / n as f64
        }
    };
    let successes = results.iter().filter(|r| r.success).count();
    let times: Vec<f64> = results
        .iter()
        .filter_map(|r| r.time_to_goal_s.map(f64::from))
        .collect();
    ScoreRow {
        group: group.to_string(),
        episodes: n,
        success: frac(&|r| r.success),
        success_ci95: wilson95(successes, n),
        collision: frac(&|r| r.collision.is_some()),
        wrong_object: frac(&|r| r.wrong_object),
        spl: if n == 0 {
            0.0
        } else {
            results.iter().map(|r| r.spl as f64).sum::<f64>() / n as f64
        },
        time_to_goal_s: (!times.is_empty()).then(|| times.iter().sum::<f64>() / times.len() as f64),
        endings: Ending::ALL
            .into_iter()
            .map(|e| (e, results.iter().filter(|r| r.ending == e).count()))
            .collect(),
        near_misses: results
            .iter()
            .filter(|r| !r.success && r.closest_to_target_m <= WRONG_OBJECT_RADIUS_M)
            .count(),
    }
}

/// Two methods run on the same episodes: how their successes pair up, episode by episode.
///
/// Two success rates measured on the same episodes are not independent, so comparing their
/// Wilson intervals is far too cautious: what tells the methods apart is only the episodes
/// where exactly one of them succeeded (`only_first`, `only_second`). McNemar's exact test
/// asks whether that split could come from a fair coin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    /// Episodes compared.
    pub episodes: usize,
    /// Both succeeded.
    pub both: usize,
    /// Only the first (the reference) succeeded.
    pub only_first: usize,
    /// Only the second succeeded.
    pub only_second: usize,
    /// Two-sided exact McNemar p-value of `only_first` against `only_second`
    /// ([`mcnemar_exact_p`]): below 0.05, the two success rates differ at the 5 % level.
    pub mcnemar_p: f64,
}

impl Paired {
    /// Successes of the second method less those of the first.
    pub fn difference(&self) -> i64 {
        self.only_second as i64 - self.only_first as i64
    }
}

/// Two-sided exact McNemar test: the probability, under a fair coin, of a split of
/// `only_first + only_second` discordant episodes at least as uneven as the one seen,
/// `min(1, 2 · Σ_{i ≤ min(b, c)} C(b + c, i) / 2^(b + c))`; 1 without discordant episodes.
pub fn mcnemar_exact_p(only_first: usize, only_second: usize) -> f64 {
    let n = only_first + only_second;
    let k = only_first.min(only_second);
    // Terms in log space: 2^-n underflows for n > 1074.
    let (mut ln_term, mut tail) = (-(n as f64) * std::f64::consts::LN_2, 0.0f64);
    for i in 0..=k {
        if i > 0 {
            ln_term += ((n - i + 1) as f64 / i as f64).ln();
        }
        tail += ln_term.exp();
    }
    (2.0 * tail).min(1.0)
}

/// The episodes of two runs to pair are not the same ones.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PairingError {
    /// Different numbers of episodes.
    #[error("cannot pair {first} episodes with {second}")]
    Count {
        /// Episodes of the first run.
        first: usize,
        /// Episodes of the second run.
        second: usize,
    },
    /// Episode `index` differs in world, kind, target or start.
    #[error(
        "episode {index} differs: {first} against {second} (world seed, scene, kind, target, start)"
    )]
    Episode {
        /// Its position in both lists.
        index: usize,
        /// The first run's episode.
        first: String,
        /// The second run's episode.
        second: String,
    },
}

/// Pairs two runs of the same episodes, in the same order. An episode is the same when its
/// world, episode kind, target and start agree; the prompt's words may differ (the
/// shuffled-prompt control of `lelan eval` pairs with the run it shuffles).
pub fn paired(first: &[&EpisodeResult], second: &[&EpisodeResult]) -> Result<Paired, PairingError> {
    if first.len() != second.len() {
        return Err(PairingError::Count {
            first: first.len(),
            second: second.len(),
        });
    }
    // The same episode: equal world, kind, target and start (exactly: the lists come from one
    // draw); the words may differ.
    let key = |s: &EpisodeSpec| {
        (
            s.scene_seed,
            s.split,
            s.scene,
            s.kind,
            s.prompt.target,
            s.start,
        )
    };
    let describe = |s: &EpisodeSpec| {
        format!(
            "(seed {}, {:?}, {:?}, {:?}, target {}, start ({} m, {} m, {} rad))",
            s.scene_seed,
            s.split,
            s.scene,
            s.kind,
            s.prompt.target,
            s.start.x_m,
            s.start.y_m,
            s.start.yaw_rad
        )
    };
    let (mut both, mut only_first, mut only_second) = (0, 0, 0);
    for (index, (a, b)) in first.iter().zip(second).enumerate() {
        if key(&a.spec) != key(&b.spec) {
            return Err(PairingError::Episode {
                index,
                first: describe(&a.spec),
                second: describe(&b.spec),
            });
        }
        match (a.success, b.success) {
            (true, true) => both += 1,
            (true, false) => only_first += 1,
            (false, true) => only_second += 1,
            (false, false) => {}
        }
    }
    Ok(Paired {
        episodes: first.len(),
        both,
        only_first,
        only_second,
        mcnemar_p: mcnemar_exact_p(only_first, only_second),
    })
}

/// A Markdown table of how the episodes of each `(label, row)` ended: one column per
/// [`Ending`], the share with the count beside it; then the near misses among the failures.
pub fn endings_markdown(rows: &[(&str, &ScoreRow)]) -> String {
    let mut s = String::from("| method | episodes |");
    for e in Ending::ALL {
        s += &format!(" {} |", e.name().replace('_', " "));
    }
    s += &format!(" failed after passing within {WRONG_OBJECT_RADIUS_M} m |\n|---|---:|");
    s += &"---:|".repeat(Ending::ALL.len() + 1);
    s.push('\n');
    for (label, r) in rows {
        let cell = |k: usize| {
            let share = if r.episodes == 0 {
                0.0
            } else {
                k as f64 / r.episodes as f64
            };
            format!(" {share:.2} ({k}) |")
        };
        s += &format!("| {label} | {} |", r.episodes);
        for e in Ending::ALL {
            s += &cell(r.endings.get(&e).copied().unwrap_or(0));
        }
        s += &cell(r.near_misses);
        s.push('\n');
    }
    s
}

/// Rows for the total, each episode kind, each prompt kind, each episode × prompt kind
/// pair and each scene kind (groups without episodes are left out).
pub fn table(results: &[EpisodeResult]) -> Vec<ScoreRow> {
    let all: Vec<&EpisodeResult> = results.iter().collect();
    let mut rows = vec![score("total", &all)];
    let mut push = |label: String, pick: &dyn Fn(&EpisodeResult) -> bool| {
        let group: Vec<&EpisodeResult> = results.iter().filter(|r| pick(r)).collect();
        if !group.is_empty() {
            rows.push(score(&label, &group));
        }
    };
    for pk in crate::prompt::PromptKind::ALL {
        push(pk.name().to_string(), &|r| r.spec.prompt.kind == pk);
    }
    for ek in crate::episode::EpisodeKind::ALL {
        push(ek.name().to_string(), &|r| r.spec.kind == ek);
        for pk in crate::prompt::PromptKind::ALL {
            push(format!("{} / {}", ek.name(), pk.name()), &|r| {
                r.spec.kind == ek && r.spec.prompt.kind == pk
            });
        }
    }
    for sk in crate::world::SceneKind::ALL {
        push(format!("scene: {}", sk.name()), &|r| r.spec.scene == sk);
    }
    rows
}

/// A Markdown table of `rows` under a `title` line.
pub fn markdown(title: &str, rows: &[ScoreRow]) -> String {
    let mut s = format!(
        "### {title}\n\n| group | episodes | success (95 % CI) | collision | wrong object | SPL | time to goal (s) |\n|---|---:|---:|---:|---:|---:|---:|\n"
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {:.2} ({:.2}–{:.2}) | {:.2} | {:.2} | {:.2} | {} |\n",
            r.group,
            r.episodes,
            r.success,
            r.success_ci95[0],
            r.success_ci95[1],
            r.collision,
            r.wrong_object,
            r.spl,
            r.time_to_goal_s
                .map_or("–".to_string(), |t| format!("{t:.1}"))
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mcnemar_exact_p_is_the_two_sided_binomial_tail() {
        // 2 against 8: 2 · (C(10,0) + C(10,1) + C(10,2)) / 2^10 = 2 · 56 / 1024.
        assert!((mcnemar_exact_p(2, 8) - 0.109_375).abs() < 1e-12);
        assert!((mcnemar_exact_p(8, 2) - 0.109_375).abs() < 1e-12);
        // 0 against 6: 2 / 64; 0 against 5: 2 / 32.
        assert!((mcnemar_exact_p(0, 6) - 0.031_25).abs() < 1e-12);
        assert!((mcnemar_exact_p(5, 0) - 0.062_5).abs() < 1e-12);
        // An even split and no discordant episode say nothing.
        assert_eq!(mcnemar_exact_p(7, 7), 1.0);
        assert_eq!(mcnemar_exact_p(0, 0), 1.0);
        // 1 500 discordant episodes, where 2^-1500 underflows: 700 against 800 gives
        // 0.010559255466711544 in exact integer arithmetic (Python's math.comb).
        let p = mcnemar_exact_p(700, 800);
        assert!((p / 0.010_559_255_466_711_544 - 1.0).abs() < 1e-9, "{p}");
    }

    #[test]
    fn wilson_interval_matches_the_closed_form() {
        // 8 of 10: centre (0.8 + 1.92/10)/1.384 = 0.7168, half 0.2164 (z = 1.96).
        let [lo, hi] = wilson95(8, 10);
        assert!(
            (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
            "{lo} {hi}"
        );
        assert_eq!(wilson95(0, 0), [0.0, 1.0]);
        let [lo, hi] = wilson95(10, 10);
        assert!(
            (hi - 1.0).abs() < 1e-9 && (lo - 0.7225).abs() < 1e-3,
            "{lo} {hi}"
        );
    }
}
