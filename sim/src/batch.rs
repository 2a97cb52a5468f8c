//! Batched inference for evaluation: many episodes stepped side by side in one thread
//! ("lanes"), each learned fleet's aircraft of all of them decided by one forward of its
//! network, a matrix–matrix product instead of one small one per episode
//! (docs/safety.md#batched-inference).
//!
//! The decisions are bit for bit those of each episode flown alone (`rollout::Runner::run`): a
//! row's forward does not depend on the rows it shares a product with
//! (`model::kernels`), and each lane draws its sampled actions from its own episode's
//! policy seed in its aircraft's order, as the policy alone would.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError, mpsc};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::draws::Draws;
use crate::metrics::EpisodeRecord;
use crate::model::ACTIONS;
use crate::policy::ppoa2c::Workspace;
use crate::policy::{ActionMode, Policy, Ppoa2cWeights, choose};
use crate::rollout::Episode;
use crate::setup::{EpisodeSetup, SetupError};
use crate::{Action, Env};

/// Lanes per thread where a learned fleet flies: enough rows per forward (~10 aircraft of
/// each fleet per episode) for the products to run in full tiles, few enough to stay in
/// cache (docs/safety.md#batched-inference).
pub const LANES: usize = 32;

/// The lanes worth flying `setup` in: [`LANES`] when a fleet's policy is learned, else 1
/// (fixed policies decide each episode alone; there is nothing to batch).
pub fn lanes_for(setup: &EpisodeSetup) -> usize {
    if setup
        .slots
        .iter()
        .any(|s| s.weights.is_some() && s.spec.kind == crate::policy::PolicyKind::Ppoa2c)
    {
        LANES
    } else {
        1
    }
}

/// A learned fleet's policy inside one lane: it acts on what the batch decided for it.
struct Decided {
    actions: Arc<Mutex<Vec<Action>>>,
}

impl Policy for Decided {
    fn name(&self) -> &str {
        "ppoa2c"
    }

    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, _env: &Env, ids: &[usize], out: &mut [Action]) {
        // The batch decided for exactly these aircraft, from this environment, this step.
        // Only this thread ever holds the lock, so a poisoned one still holds the decisions.
        let a = self.actions.lock().unwrap_or_else(PoisonError::into_inner);
        for (o, &d) in out.iter_mut().zip(a.iter()).take(ids.len()) {
            *o = d;
        }
    }
}

/// A learned fleet: its weights, how it picks actions, and each lane's decisions.
struct Learned {
    fleet: usize,
    weights: Arc<Ppoa2cWeights>,
    mode: ActionMode,
    decided: Vec<Arc<Mutex<Vec<Action>>>>,
    rngs: Vec<ChaCha8Rng>,
}

/// An episode to fly: its index, its seed, and draws to fly in place of the seed's own.
#[derive(Debug, Clone)]
pub struct Planned {
    /// Episode index (the record's `episode`).
    pub index: u64,
    /// Episode seed: its noise and the policies' draws, and its launch slots and winds
    /// unless `draws` replaces them.
    pub seed: u64,
    /// Launch slots and winds in place of the seed's ([`Env::reset_with`]).
    pub draws: Option<Arc<Draws>>,
}

/// A flown episode: its record and how near it came to an NMAC.
#[derive(Debug, Clone)]
pub struct Flown {
    /// The episode's record.
    pub record: EpisodeRecord,
    /// The least distance between two active aircraft of different routes at any decision
    /// step ([`Env::closest_pair_m`]), metres; 0 when
    /// the episode had an NMAC (infinite when not measured).
    pub closest_m: f64,
}

/// Episodes stepped side by side with batched forwards of the learned fleets.
pub struct Lanes {
    setup: EpisodeSetup,
    lanes: usize,
    ws: Workspace,
    own: Vec<[f32; crate::model::FEATURES]>,
    logits: Vec<f32>,
    values: Vec<f32>,
}

impl Lanes {
    /// Up to `lanes` episodes of `setup` at once (at least 1).
    pub fn new(setup: EpisodeSetup, lanes: usize) -> Self {
        Self {
            setup,
            lanes: lanes.max(1),
            ws: Workspace::default(),
            own: Vec::new(),
            logits: Vec::new(),
            values: Vec::new(),
        }
    }

    /// Flies every `(episode index, seed)` of `episodes` to its end and hands each record to
    /// `done` as its episode ends (so not in index order).
    pub fn run(
        &mut self,
        episodes: &mut dyn Iterator<Item = (u64, u64)>,
        done: &mut dyn FnMut(EpisodeRecord),
    ) -> Result<(), SetupError> {
        let mut planned = episodes.map(|(index, seed)| Planned {
            index,
            seed,
            draws: None,
        });
        self.run_planned(&mut planned, false, &mut |f| done(f.record))
    }

    /// Flies every planned episode to its end, each with its draws where it has them, and
    /// hands each to `done` as it ends; with `closest`, measures how near each came to an
    /// NMAC (else [`Flown::closest_m`] is infinite).
    pub fn run_planned(
        &mut self,
        episodes: &mut dyn Iterator<Item = Planned>,
        closest: bool,
        done: &mut dyn FnMut(Flown),
    ) -> Result<(), SetupError> {
        let nf = self.setup.slots.len();
        let mut learned: Vec<Learned> = (0..nf)
            .filter_map(|f| {
                let s = &self.setup.slots[f];
                let w = s.weights.as_ref()?;
                (s.spec.kind == crate::policy::PolicyKind::Ppoa2c).then(|| Learned {
                    fleet: f,
                    weights: Arc::clone(w),
                    mode: s.mode,
                    decided: Vec::new(),
                    rngs: Vec::new(),
                })
            })
            .collect();
        let mut lanes: Vec<Option<(Episode, f64)>> = Vec::with_capacity(self.lanes);
        for _ in 0..self.lanes {
            let Some(p) = episodes.next() else {
                break;
            };
            let (env, mut policies) = self.setup.build()?;
            for l in &mut learned {
                let slot = Arc::new(Mutex::new(Vec::new()));
                policies[l.fleet] = Box::new(Decided {
                    actions: Arc::clone(&slot),
                });
                l.decided.push(slot);
                l.rngs.push(rng(p.seed, l.fleet));
            }
            let ep = Episode::start_drawn(
                env,
                policies,
                Vec::new(),
                p.index,
                p.seed,
                p.draws.as_deref(),
            );
            lanes.push(Some((ep, f64::INFINITY)));
        }
        let flown = |rec: EpisodeRecord, c: f64| Flown {
            closest_m: if rec.nmac_total > 0 { 0.0 } else { c },
            record: rec,
        };
        while lanes.iter().any(Option::is_some) {
            for l in &mut learned {
                self.decide(l, &lanes);
            }
            for (k, lane) in lanes.iter_mut().enumerate() {
                let Some((ep, near)) = lane else { continue };
                ep.step();
                if closest {
                    *near = near.min(ep.env().closest_pair_m());
                }
                if !ep.is_done() {
                    continue;
                }
                match episodes.next() {
                    Some(p) => {
                        let rec = ep.restart_drawn(p.index, p.seed, p.draws.as_deref());
                        done(flown(rec, std::mem::replace(near, f64::INFINITY)));
                        for l in &mut learned {
                            l.rngs[k] = rng(p.seed, l.fleet);
                        }
                    }
                    None => {
                        if let Some((ep, near)) = lane.take() {
                            done(flown(ep.finish().0, near));
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// One forward of `l`'s network over its aircraft in every open lane, then each lane's
    /// actions from its own draws.
    fn decide(&mut self, l: &mut Learned, lanes: &[Option<(Episode, f64)>]) {
        let f = l.fleet;
        let open = || lanes.iter().flatten().map(|(ep, _)| ep.env());
        self.own.clear();
        for env in open() {
            self.own.extend(
                env.fleet_active(f)
                    .iter()
                    .map(|&i| *env.ownship_features(i)),
            );
        }
        let intr = open().flat_map(|env| {
            env.fleet_active(f)
                .iter()
                .map(move |&i| &env.intruder_features(i)[..env.intruder_count(i)])
        });
        l.weights.forward_iter(
            &self.own,
            intr,
            &mut self.ws,
            &mut self.logits,
            &mut self.values,
        );
        let mut row = 0;
        for (k, lane) in lanes.iter().enumerate() {
            let Some((ep, _)) = lane else { continue };
            let n = ep.env().fleet_active(f).len();
            let mut out = l.decided[k].lock().unwrap_or_else(PoisonError::into_inner);
            out.clear();
            for r in row..row + n {
                let (a, _) = choose(
                    &self.logits[r * ACTIONS..(r + 1) * ACTIONS],
                    l.mode,
                    &mut l.rngs[k],
                );
                out.push(Action::ALL[a]);
            }
            row += n;
        }
    }
}

/// Runs episodes `0..episodes` of `setup` (episode `i` with seed
/// [`crate::seed::eval_episode`]`(seed, i)`) on `threads` threads, each flying
/// [`lanes_for`] episodes side by side with batched forwards of the learned
/// fleets (a set-up that does not build stops the run and is returned); `done` sees each
/// record as it arrives, on the caller's thread. Records come back in episode order and are
/// those each episode gives alone, so the result depends neither on the thread count nor on
/// the batching: what `skysep eval` and Python's `skysep.evaluate` run.
pub fn evaluate(
    setup: &EpisodeSetup,
    episodes: u64,
    seed: u64,
    threads: usize,
    done: &mut dyn FnMut(&EpisodeRecord),
) -> Result<Vec<EpisodeRecord>, SetupError> {
    setup.build()?;
    let next = AtomicU64::new(0);
    let (tx, rx) = mpsc::channel::<EpisodeRecord>();
    let mut records: Vec<Option<EpisodeRecord>> = vec![None; episodes as usize];
    let lanes = lanes_for(setup);
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            let (tx, next) = (tx.clone(), &next);
            s.spawn(move || {
                let mut todo = std::iter::from_fn(|| {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    (i < episodes).then(|| (i, crate::seed::eval_episode(seed, i)))
                });
                // The set-up built above, so it builds here too.
                let _ = Lanes::new(setup.clone(), lanes).run(&mut todo, &mut |r| {
                    let _ = tx.send(r);
                });
            });
        }
        drop(tx);
        for rec in rx {
            done(&rec);
            let i = rec.episode as usize;
            records[i] = Some(rec);
        }
    });
    Ok(records.into_iter().flatten().collect())
}

/// Flies every episode of `plan` on `threads` threads of `lanes` lanes each, with `closest`
/// measuring how near each came to an NMAC, and returns them in episode index order (so the result does
/// not depend on the threads or lanes); `tick` is called, on a worker thread, as each ends.
pub fn fly(
    setup: &EpisodeSetup,
    plan: &[Planned],
    threads: usize,
    lanes: usize,
    closest: bool,
    tick: &(dyn Fn() + Sync),
) -> Result<Vec<Flown>, SetupError> {
    setup.build()?;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut out: Vec<Flown> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads.max(1))
            .map(|_| {
                let next = &next;
                s.spawn(move || {
                    let mut todo = std::iter::from_fn(|| {
                        plan.get(next.fetch_add(1, Ordering::Relaxed)).cloned()
                    });
                    let mut got = Vec::new();
                    // The set-up built above, so it builds here too.
                    let _ = Lanes::new(setup.clone(), lanes).run_planned(
                        &mut todo,
                        closest,
                        &mut |f| {
                            tick();
                            got.push(f);
                        },
                    );
                    got
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    out.sort_by_key(|f| f.record.episode);
    Ok(out)
}

/// The draws of fleet `f`'s policy in the episode of `seed`, as [`crate::policy::Ppoa2cPolicy`]
/// is reset to.
fn rng(seed: u64, f: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(crate::seed::policy(seed, f))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Scenario;
    use crate::model::{NetSpec, random_weights, to_safetensors};
    use crate::policy::PolicySpec;
    use crate::rollout::Runner;

    fn setup(specs: [&str; 2], mode: ActionMode) -> EpisodeSetup {
        let sc = Arc::new(Scenario::frisco());
        let specs: Vec<PolicySpec> = specs.iter().map(|s| s.parse().unwrap()).collect();
        let weights: Vec<Option<Arc<Ppoa2cWeights>>> = specs
            .iter()
            .enumerate()
            .map(|(f, s)| {
                (s.kind == crate::policy::PolicyKind::Ppoa2c).then(|| {
                    let t = random_weights(NetSpec::default(), 11 + f as u64);
                    Arc::new(
                        Ppoa2cWeights::from_safetensors(&to_safetensors(&t, 1).unwrap()).unwrap(),
                    )
                })
            })
            .collect();
        EpisodeSetup::new(sc, Default::default()).with_slots(&specs, &weights, mode)
    }

    #[test]
    fn an_aircrafts_logits_and_value_are_the_same_bits_in_any_batch() {
        let t = random_weights(NetSpec::default(), 4);
        let w = Ppoa2cWeights::from_safetensors(&to_safetensors(&t, 1).unwrap()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut f = || -> [f32; 4] {
            std::array::from_fn(|_| rand::Rng::random_range(&mut rng, -1.0..1.0))
        };
        // 11 aircraft with 0 to 10 intruders: rows land in 4-row tiles and remainders.
        let own: Vec<[f32; 4]> = (0..11).map(|_| f()).collect();
        let intr: Vec<Vec<[f32; 4]>> = (0..11).map(|k| (0..k).map(|_| f()).collect()).collect();
        let mut ws = Workspace::default();
        let (mut logits, mut values) = (Vec::new(), Vec::new());
        w.forward_iter(
            &own,
            intr.iter().map(Vec::as_slice),
            &mut ws,
            &mut logits,
            &mut values,
        );
        for k in 0..own.len() {
            let (mut l1, mut v1) = (Vec::new(), Vec::new());
            w.forward_iter(&own[k..=k], [intr[k].as_slice()], &mut ws, &mut l1, &mut v1);
            let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&l1),
                bits(&logits[3 * k..3 * k + 3]),
                "aircraft {k}'s logits"
            );
            assert_eq!(v1[0].to_bits(), values[k].to_bits(), "aircraft {k}'s value");
        }
    }

    #[test]
    fn episodes_flown_in_lanes_give_the_records_each_gives_alone() {
        for (specs, mode) in [
            (["ppoa2c:X", "ppoa2c:Y"], ActionMode::Sample),
            (["ppoa2c:X", "ppoa2c:Y"], ActionMode::Greedy),
            (["rule-based:X", "ppoa2c:Y"], ActionMode::Sample),
        ] {
            let s = setup(specs, mode);
            let seeds: Vec<(u64, u64)> = (0..13)
                .map(|i| (i, crate::seed::eval_episode(5, i)))
                .collect();
            let (mut env, mut pol) = s.build().unwrap();
            let alone: Vec<EpisodeRecord> = seeds
                .iter()
                .map(|&(i, seed)| Runner::default().run(&mut env, &mut pol, i, seed))
                .collect();
            for lanes in [1, 4, 13, 32] {
                let mut got = Vec::new();
                Lanes::new(s.clone(), lanes)
                    .run(&mut seeds.iter().copied(), &mut |r| got.push(r))
                    .unwrap();
                got.sort_by_key(|r| r.episode);
                assert_eq!(got.len(), alone.len());
                for (g, a) in got.iter().zip(&alone) {
                    assert_eq!(
                        g, a,
                        "{specs:?} {mode:?}, {lanes} lanes, episode {}",
                        a.episode
                    );
                }
            }
        }
    }

    #[test]
    fn an_episode_flown_with_its_seeds_own_draws_is_that_seeds_episode() {
        let mut s = setup(["rule-based:X", "ppoa2c:Y"], ActionMode::Sample);
        let mut sc = (*s.scenario).clone();
        sc.disturbance.wind_mps = 3.0;
        sc.disturbance.position_noise_m = 5.0;
        s.scenario = Arc::new(sc);
        let plan: Vec<Planned> = (0..6)
            .map(|i| {
                let seed = crate::seed::eval_episode(2, i);
                Planned {
                    index: i,
                    seed,
                    draws: (i % 2 == 0).then(|| Arc::new(Draws::of_seed(&s.scenario, seed))),
                }
            })
            .collect();
        let (mut env, mut pol) = s.build().unwrap();
        let mut got = Vec::new();
        Lanes::new(s.clone(), 4)
            .run_planned(&mut plan.iter().cloned(), true, &mut |f| got.push(f))
            .unwrap();
        got.sort_by_key(|f| f.record.episode);
        for (f, p) in got.iter().zip(&plan) {
            let alone = Runner::default().run(&mut env, &mut pol, p.index, p.seed);
            assert_eq!(f.record, alone, "episode {}", p.index);
            assert!(
                f.closest_m.is_finite() && f.closest_m >= 0.0,
                "{}",
                f.closest_m
            );
            assert_eq!(f.closest_m == 0.0, alone.nmac_total > 0);
            // Below d_NMAC at a step's end is an NMAC that step's continuous detection saw.
            if alone.nmac_total == 0 {
                assert!(
                    f.closest_m >= s.scenario.separation.nmac_m,
                    "{}",
                    f.closest_m
                );
            }
        }
    }

    #[test]
    fn other_draws_change_the_episode_and_are_flown_as_given() {
        let s = setup(["rule-based:X", "rule-based:Y"], ActionMode::Greedy);
        let seed = crate::seed::eval_episode(0, 0);
        let own = Draws::of_seed(&s.scenario, seed);
        let mut other = own.clone();
        other.slots[0] = vec![0, 1, 2, 3, 4];
        let fly = |d: &Draws| {
            let mut got = Vec::new();
            let p = Planned {
                index: 0,
                seed,
                draws: Some(Arc::new(d.clone())),
            };
            Lanes::new(s.clone(), 1)
                .run_planned(&mut std::iter::once(p), true, &mut |f| got.push(f))
                .unwrap();
            got.pop().unwrap()
        };
        let (a, b) = (fly(&own), fly(&other));
        assert_ne!(a.record, b.record);
        assert!(a.closest_m.is_finite() && b.closest_m.is_finite());
    }
}
