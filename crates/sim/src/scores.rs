//! Scores over episodes, grouped as the paper's tables: success (with a 95 % Wilson
//! interval), collision rate, wrong-object rate, SPL, time to goal and how the episodes
//! ended; JSON and Markdown.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::episode::{Ending, EpisodeResult, WRONG_OBJECT_RADIUS_M};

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
