//! Whether a coordinator journal (`episodes.jsonl`) holds exactly its campaign: what
//! `skysep journal check` and the chaos test assert after a run (docs/service.md).

use std::collections::BTreeSet;

use anyhow::{Context, bail, ensure};
use skysep_sim::seed;

/// Records of one journal, by phase.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct JournalCount {
    /// Training episodes recorded.
    pub train: u64,
    /// Evaluation episodes recorded.
    pub eval: u64,
}

/// Checks a journal's text (`episodes.jsonl`): every line a record of a campaign index below
/// its phase's target, with the seed the campaign derives for it, of at least one step, and
/// none twice; then that both phases are complete. `name` labels errors.
pub fn check_journal(
    text: &str,
    name: &str,
    campaign_seed: u64,
    episodes: u64,
    eval_episodes: u64,
) -> anyhow::Result<JournalCount> {
    let mut train = BTreeSet::new();
    let mut eval = BTreeSet::new();
    for (n, line) in text.lines().enumerate() {
        let at = || format!("{name}:{}", n + 1);
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{}: not a record", at()))?;
        let idx = v["record"]["episode"]
            .as_u64()
            .with_context(|| format!("{}: record.episode", at()))?;
        let sd = v["record"]["seed"]
            .as_u64()
            .with_context(|| format!("{}: record.seed", at()))?;
        let steps = v["record"]["steps"].as_u64().unwrap_or(0);
        ensure!(steps > 0, "{}: an episode of 0 steps", at());
        let (set, want, target) = match v["phase"].as_str() {
            Some("train") => (
                &mut train,
                seed::train_episode(campaign_seed, idx),
                episodes,
            ),
            Some("eval") => (
                &mut eval,
                seed::eval_episode(campaign_seed, idx),
                eval_episodes,
            ),
            p => bail!("{}: phase {p:?}", at()),
        };
        ensure!(idx < target, "{}: index {idx} ≥ target {target}", at());
        ensure!(
            sd == want,
            "{}: seed {sd} is not episode {idx}'s ({want})",
            at()
        );
        ensure!(set.insert(idx), "{}: episode {idx} recorded twice", at());
    }
    let c = JournalCount {
        train: train.len() as u64,
        eval: eval.len() as u64,
    };
    ensure!(
        c.train == episodes && c.eval == eval_episodes,
        "{name} has {} + {} episodes, want {episodes} + {eval_episodes}",
        c.train,
        c.eval
    );
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(phase: &str, idx: u64, sd: u64, steps: u64) -> String {
        format!(r#"{{"phase":"{phase}","record":{{"episode":{idx},"seed":{sd},"steps":{steps}}}}}"#)
    }

    fn exact(seed_: u64) -> Vec<String> {
        let mut v: Vec<String> = (0..3)
            .map(|i| line("train", i, seed::train_episode(seed_, i), 10))
            .collect();
        v.push(line("eval", 0, seed::eval_episode(seed_, 0), 10));
        v
    }

    #[test]
    fn a_journal_with_exactly_the_campaign_passes() {
        let c = check_journal(&exact(7).join("\n"), "j", 7, 3, 1).unwrap();
        assert_eq!(c, JournalCount { train: 3, eval: 1 });
    }

    #[test]
    fn a_duplicate_a_missing_episode_or_a_wrong_seed_fails_naming_the_line() {
        let mut dup = exact(7);
        dup.push(dup[1].clone());
        let e = check_journal(&dup.join("\n"), "j", 7, 3, 1).unwrap_err();
        assert!(
            e.to_string().contains("j:5: episode 1 recorded twice"),
            "{e}"
        );
        let short = exact(7)[1..].join("\n");
        let e = check_journal(&short, "j", 7, 3, 1).unwrap_err();
        assert!(e.to_string().contains("has 2 + 1 episodes"), "{e}");
        let e = check_journal(&exact(8).join("\n"), "j", 7, 3, 1).unwrap_err();
        assert!(e.to_string().contains("j:1: seed"), "{e}");
    }
}
