//! `skysep._skysep`: the Python extension under the `skysep` package (python/skysep, whose
//! PettingZoo and Gymnasium environments are built on it; docs/python.md).
//!
//! A thin binding over `skysep-sim`: scenarios, episodes stepped from Python
//! ([`skysep_sim::stepper`]), many of them in one call, the fleet policies and the Table I
//! evaluation. Arrays cross as numpy arrays in the stepper's flat layout; every value that
//! comes from Python is checked here and refused with a `ValueError` naming it.

use std::sync::{Arc, Mutex, MutexGuard};

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use numpy::{PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use skysep_sim::metrics::Summary;
use skysep_sim::model::ACTIONS;
use skysep_sim::observation::FEATURES;
use skysep_sim::policy::{
    ActionMode, Policy as SimPolicy, PolicyKind, PolicySpec, Ppoa2cWeights, RuleParams,
};
use skysep_sim::scenario::AircraftConfig;
use skysep_sim::stepper::{Arrays, Batch, Stepper};
use skysep_sim::{Action, Outcome, Status};

fn value_error(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// Locks a mutex, turning poisoning (a panic in an earlier call) into a Python error.
fn lock<T>(m: &Mutex<T>) -> PyResult<MutexGuard<'_, T>> {
    m.lock()
        .map_err(|_| PyRuntimeError::new_err("an earlier call failed inside skysep; recreate it"))
}

/// A validated scenario: the built-in Frisco layout, a TOML file or TOML text.
#[pyclass(module = "skysep._skysep", frozen)]
struct Scenario {
    inner: Arc<skysep_sim::Scenario>,
}

impl Scenario {
    /// `sc`, unless it has a traffic mix: the arrays `Episode` and `Batch` hand out have one
    /// size per scenario, and a mix changes the aircraft with each episode.
    fn fixed_traffic(sc: skysep_sim::Scenario) -> PyResult<Self> {
        if !sc.traffic_multiples().is_empty() {
            return Err(value_error(
                "traffic.multiples: the Python bindings fly one traffic per scenario; \
                 load the file without its [traffic] mix (or one file per multiple)",
            ));
        }
        Ok(Self {
            inner: Arc::new(sc),
        })
    }
}

#[pymethods]
impl Scenario {
    /// The built-in Frisco scenario (path None), or the scenario TOML file at `path`.
    #[staticmethod]
    #[pyo3(signature = (path=None))]
    fn load(path: Option<std::path::PathBuf>) -> PyResult<Self> {
        let sc = match path {
            None => skysep_sim::Scenario::frisco(),
            Some(p) => {
                let text = std::fs::read_to_string(&p).map_err(|e| {
                    value_error(format!("scenario: cannot read {}: {e}", p.display()))
                })?;
                skysep_sim::Scenario::from_toml_str(&text, &p.display().to_string())
                    .map_err(|e| value_error(e.to_string()))?
            }
        };
        Self::fixed_traffic(sc)
    }

    /// A scenario from TOML text (`origin` names it in errors).
    #[staticmethod]
    #[pyo3(signature = (text, origin="<string>"))]
    fn from_toml(text: &str, origin: &str) -> PyResult<Self> {
        let sc = skysep_sim::Scenario::from_toml_str(text, origin)
            .map_err(|e| value_error(e.to_string()))?;
        Self::fixed_traffic(sc)
    }

    /// Its name.
    #[getter]
    fn name(&self) -> String {
        self.inner.name.clone()
    }

    /// Fleet (company) names, in scenario order.
    #[getter]
    fn fleets(&self) -> Vec<String> {
        self.inner.fleets.iter().map(|f| f.name.clone()).collect()
    }

    /// Each fleet's default aircraft configuration.
    #[getter]
    fn default_configs(&self) -> Vec<String> {
        self.inner.fleets.iter().map(|f| f.config.clone()).collect()
    }

    /// Aircraft configuration names.
    #[getter]
    fn configs(&self) -> Vec<String> {
        self.inner.configs.keys().cloned().collect()
    }

    /// Fleet index of each aircraft, by aircraft id.
    #[getter]
    fn aircraft_fleets(&self) -> Vec<usize> {
        self.inner
            .fleets
            .iter()
            .enumerate()
            .flat_map(|(f, fl)| std::iter::repeat_n(f, fl.aircraft()))
            .collect()
    }

    /// Intruder slots per observation (aircraft − 1).
    #[getter]
    fn max_intruders(&self) -> usize {
        self.inner.max_intruders()
    }

    /// Features per ownship or intruder row.
    #[getter]
    fn features(&self) -> usize {
        FEATURES
    }

    /// Decision steps in the horizon.
    #[getter]
    fn horizon_steps(&self) -> u32 {
        self.inner.horizon_steps
    }

    /// Decision step, seconds.
    #[getter]
    fn dt_s(&self) -> f64 {
        self.inner.timing.dt_s
    }

    /// The scenario as TOML (what `skysep` reads back).
    fn to_toml(&self) -> String {
        self.inner.to_toml()
    }
}

/// Parses a fleet entry: a configuration name (the caller decides for that fleet) or a
/// policy spec `KIND:CONFIG[@WEIGHTS]` (that policy decides).
fn fleet_entry(
    sc: &skysep_sim::Scenario,
    f: usize,
    entry: &str,
) -> PyResult<(AircraftConfig, Option<PolicySpec>)> {
    let field = format!("fleets[{}] ({})", f, sc.fleets[f].name);
    if entry.contains(':') {
        let spec: PolicySpec = entry
            .parse()
            .map_err(|e| value_error(format!("{field}: {e}")))?;
        let cfg = spec
            .resolve_config(sc)
            .map_err(|e| value_error(format!("{field}: {e}")))?;
        Ok((cfg, Some(spec)))
    } else {
        let cfg = PolicySpec::new(PolicyKind::Random, entry)
            .resolve_config(sc)
            .map_err(|e| value_error(format!("{field}: {e}")))?;
        Ok((cfg, None))
    }
}

/// Reads the weights a ppoa2c spec names.
fn load_weights(spec: &PolicySpec, field: &str) -> PyResult<Option<Arc<Ppoa2cWeights>>> {
    let Some(path) = &spec.checkpoint else {
        return Ok(None);
    };
    let bytes = std::fs::read(path)
        .map_err(|e| value_error(format!("{field}: cannot read {}: {e}", path.display())))?;
    let w = Ppoa2cWeights::from_safetensors(&bytes)
        .map_err(|e| value_error(format!("{field}: {}: {e}", path.display())))?;
    Ok(Some(Arc::new(w)))
}

fn parse_rule_params(json: Option<&str>) -> PyResult<RuleParams> {
    match json {
        None => Ok(RuleParams::default()),
        Some(s) => serde_json::from_str(s).map_err(|e| value_error(format!("rule_params: {e}"))),
    }
}

fn action_mode(s: &str) -> PyResult<ActionMode> {
    match s {
        "greedy" => Ok(ActionMode::Greedy),
        "sample" => Ok(ActionMode::Sample),
        other => Err(value_error(format!(
            "ppo_actions: `{other}` is not one of greedy, sample"
        ))),
    }
}

/// Fleet entries resolved into configurations and fixed policies.
struct Fleets {
    configs: Vec<AircraftConfig>,
    specs: Vec<Option<PolicySpec>>,
    weights: Vec<Option<Arc<Ppoa2cWeights>>>,
    rule: RuleParams,
    mode: ActionMode,
}

impl Fleets {
    fn parse(
        sc: &skysep_sim::Scenario,
        entries: Option<Vec<String>>,
        rule: Option<&str>,
        mode: &str,
    ) -> PyResult<Self> {
        let entries =
            entries.unwrap_or_else(|| sc.fleets.iter().map(|f| f.config.clone()).collect());
        if entries.len() != sc.fleets.len() {
            return Err(value_error(format!(
                "fleets: {} entries for a scenario with {} fleets ({})",
                entries.len(),
                sc.fleets.len(),
                sc.fleets
                    .iter()
                    .map(|f| f.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        let mut out = Self {
            configs: Vec::new(),
            specs: Vec::new(),
            weights: Vec::new(),
            rule: parse_rule_params(rule)?,
            mode: action_mode(mode)?,
        };
        for (f, e) in entries.iter().enumerate() {
            let (cfg, spec) = fleet_entry(sc, f, e)?;
            let w = match &spec {
                Some(s) => load_weights(s, &format!("fleets[{f}]"))?,
                None => None,
            };
            if let Some(s) = &spec {
                s.build(out.rule, w.as_ref(), out.mode)
                    .map_err(|e| value_error(format!("fleets[{f}]: {e}")))?;
            }
            out.configs.push(cfg);
            out.specs.push(spec);
            out.weights.push(w);
        }
        Ok(out)
    }

    fn fixed(&self) -> Vec<Option<Box<dyn SimPolicy>>> {
        self.specs
            .iter()
            .zip(&self.weights)
            .map(|(s, w)| {
                s.as_ref()
                    .and_then(|s| s.build(self.rule, w.as_ref(), self.mode).ok())
            })
            .collect()
    }
}

fn actions_from(
    values: &[i64],
    field: &str,
    decides: impl Fn(usize) -> bool,
) -> PyResult<Vec<Action>> {
    values
        .iter()
        .enumerate()
        .map(|(j, &a)| {
            if !decides(j) {
                return Ok(Action::Hold);
            }
            usize::try_from(a)
                .ok()
                .and_then(Action::from_index)
                .ok_or_else(|| {
                    value_error(format!(
                        "{field}[{j}]: action {a} is not 0 (decelerate), 1 (hold) or 2 (accelerate)"
                    ))
                })
        })
        .collect()
}

/// The arrays of a call as a dict of numpy arrays shaped `[S, N, ...]` (or `[N, ...]` when
/// `single`).
fn arrays_dict<'py>(
    py: Python<'py>,
    a: Arrays,
    s: usize,
    n: usize,
    k: usize,
    single: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let shape = |dims: &[usize]| -> Vec<usize> {
        if single {
            dims[1..].to_vec()
        } else {
            dims.to_vec()
        }
    };
    let err = |e: numpy::ndarray::ShapeError| PyRuntimeError::new_err(e.to_string());
    d.set_item(
        "ownship",
        numpy::ndarray::ArrayD::from_shape_vec(shape(&[s, n, FEATURES]), a.own)
            .map_err(err)?
            .into_pyarray(py),
    )?;
    d.set_item(
        "intruders",
        numpy::ndarray::ArrayD::from_shape_vec(shape(&[s, n, k, FEATURES]), a.intr)
            .map_err(err)?
            .into_pyarray(py),
    )?;
    d.set_item(
        "mask",
        numpy::ndarray::ArrayD::from_shape_vec(shape(&[s, n, k]), a.mask)
            .map_err(err)?
            .into_pyarray(py),
    )?;
    for (name, v) in [
        ("decides", a.decides),
        ("terminated", a.terminated),
        ("truncated", a.truncated),
    ] {
        d.set_item(
            name,
            numpy::ndarray::ArrayD::from_shape_vec(shape(&[s, n]), v)
                .map_err(err)?
                .into_pyarray(py),
        )?;
    }
    d.set_item(
        "reward",
        numpy::ndarray::ArrayD::from_shape_vec(shape(&[s, n]), a.reward)
            .map_err(err)?
            .into_pyarray(py),
    )?;
    if !single {
        d.set_item(
            "episode_done",
            Array1::from(a.episode_done).into_pyarray(py),
        )?;
    }
    Ok(d)
}

fn to_json<T: serde::Serialize>(v: &T) -> PyResult<String> {
    serde_json::to_string(v).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

/// One episode stepped from Python: the fleets given as configuration names are decided by
/// the caller, those given as policy specs by that policy.
#[pyclass(module = "skysep._skysep")]
struct Episode {
    inner: Mutex<Stepper>,
    n: usize,
    k: usize,
}

#[pymethods]
impl Episode {
    /// An episode of `scenario` with one entry per fleet in `fleets` (default: each fleet's
    /// configuration, all decided by the caller). Call `reset` before stepping.
    #[new]
    #[pyo3(signature = (scenario, fleets=None, rule_params=None, ppo_actions="greedy"))]
    fn new(
        scenario: &Scenario,
        fleets: Option<Vec<String>>,
        rule_params: Option<&str>,
        ppo_actions: &str,
    ) -> PyResult<Self> {
        let sc = &scenario.inner;
        let fl = Fleets::parse(sc, fleets, rule_params, ppo_actions)?;
        let stepper = Stepper::new(Arc::clone(sc), fl.configs.clone(), fl.fixed());
        let n = sc.aircraft_count();
        let k = stepper.env().max_intruders();
        Ok(Self {
            inner: Mutex::new(stepper),
            n,
            k,
        })
    }

    /// Starts the episode with seed `seed` (`episode` is its index in records) and takes the
    /// steps before the first decision of the caller; returns the arrays (`step`'s).
    #[pyo3(signature = (seed, episode=0))]
    fn reset<'py>(&self, py: Python<'py>, seed: u64, episode: u64) -> PyResult<Bound<'py, PyDict>> {
        let mut s = lock(&self.inner)?;
        s.reset(episode, seed);
        arrays_dict(py, s.arrays(), 1, self.n, self.k, true)
    }

    /// One decision step with `actions[i]` (0 decelerate, 1 hold, 2 accelerate) for each
    /// aircraft `i` that decides (other entries are not read), then the steps until the
    /// caller decides again. Returns ownship `[N, F]`, intruders `[N, K, F]`, mask `[N, K]`,
    /// decides, reward, terminated and truncated `[N]`.
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: PyReadonlyArray1<'py, i64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mut s = lock(&self.inner)?;
        let values = actions
            .as_slice()
            .map_err(|_| value_error("actions: must be a contiguous int64 array"))?;
        if values.len() != self.n {
            return Err(value_error(format!(
                "actions: {} entries for {} aircraft",
                values.len(),
                self.n
            )));
        }
        let acts = actions_from(values, "actions", |i| s.decides(i))?;
        s.step(&acts);
        arrays_dict(py, s.arrays(), 1, self.n, self.k, true)
    }

    /// Whether every aircraft has launched and ended.
    #[getter]
    fn is_over(&self) -> PyResult<bool> {
        Ok(lock(&self.inner)?.is_over())
    }

    /// Decision steps taken so far.
    #[getter]
    fn steps(&self) -> PyResult<u32> {
        Ok(lock(&self.inner)?.env().steps())
    }

    /// Decision steps the last call took.
    #[getter]
    fn last_steps(&self) -> PyResult<u32> {
        Ok(lock(&self.inner)?.last_steps())
    }

    /// Episode time, seconds.
    #[getter]
    fn time_s(&self) -> PyResult<f64> {
        Ok(lock(&self.inner)?.env().time_s())
    }

    /// Every aircraft's state: x, y (metres east/north), v (m/s), s (metres along its route),
    /// status (0 waiting, 1 flying, 2 arrived, 3 lost in an NMAC, 4 truncated), last action.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = lock(&self.inner)?;
        let ac = s.env().aircraft();
        let d = PyDict::new(py);
        let col = |f: &dyn Fn(&skysep_sim::AircraftState) -> f64| -> Vec<f64> {
            ac.iter().map(f).collect()
        };
        d.set_item("x", PyArray1::from_vec(py, col(&|a| a.pos.x)))?;
        d.set_item("y", PyArray1::from_vec(py, col(&|a| a.pos.y)))?;
        d.set_item("v", PyArray1::from_vec(py, col(&|a| a.v)))?;
        d.set_item("s", PyArray1::from_vec(py, col(&|a| a.s)))?;
        let status: Vec<i8> = ac
            .iter()
            .map(|a| match a.status {
                Status::Pending => 0,
                Status::Active => 1,
                Status::Done(Outcome::Success) => 2,
                Status::Done(Outcome::Nmac) => 3,
                Status::Done(Outcome::Truncated) => 4,
            })
            .collect();
        d.set_item("status", PyArray1::from_vec(py, status))?;
        let last: Vec<i64> = ac.iter().map(|a| a.last_action.index() as i64).collect();
        d.set_item("last_action", PyArray1::from_vec(py, last))?;
        Ok(d)
    }

    /// NMACs of the last call, as JSON (`t_s`, `aircraft`, `fleets`, `d_min_m`, ...).
    fn nmacs_json(&self) -> PyResult<String> {
        to_json(&lock(&self.inner)?.nmacs())
    }

    /// The episode's record so far, as JSON (what `skysep eval` writes to episodes.json).
    fn record_json(&self) -> PyResult<String> {
        to_json(&lock(&self.inner)?.record())
    }
}

/// Many episodes stepped in one call, each starting the next as soon as it ends.
#[pyclass(module = "skysep._skysep")]
struct Episodes {
    inner: Mutex<Batch>,
    s: usize,
    n: usize,
    k: usize,
}

#[pymethods]
impl Episodes {
    /// `num` episodes of `scenario` at once (fleets as `Episode`), running episodes
    /// 0, 1, 2, ... of base seed `seed` (`skysep eval --seed SEED`'s episodes).
    #[new]
    #[pyo3(signature = (scenario, num, seed=0, fleets=None, rule_params=None, ppo_actions="greedy"))]
    fn new(
        scenario: &Scenario,
        num: usize,
        seed: u64,
        fleets: Option<Vec<String>>,
        rule_params: Option<&str>,
        ppo_actions: &str,
    ) -> PyResult<Self> {
        if !(1..=65_536).contains(&num) {
            return Err(value_error(format!(
                "num: {num} episodes; from 1 to 65536 at once"
            )));
        }
        let sc = &scenario.inner;
        // An episode holds about 40 bytes per pair of aircraft (distances, intruder rows).
        let n = sc.aircraft_count() as u128;
        let bytes = num as u128 * n * n * 40;
        if bytes > 16 << 30 {
            return Err(value_error(format!(
                "num: {num} episodes of {n} aircraft would need about {} GiB; use fewer at once",
                bytes >> 30
            )));
        }
        let fl = Fleets::parse(sc, fleets, rule_params, ppo_actions)?;
        let steppers = (0..num)
            .map(|_| Stepper::new(Arc::clone(sc), fl.configs.clone(), fl.fixed()))
            .collect();
        let batch = Batch::new(steppers, seed);
        let (n, k) = (batch.aircraft(), batch.max_intruders());
        Ok(Self {
            inner: Mutex::new(batch),
            s: num,
            n,
            k,
        })
    }

    /// The observations before the first step (as `step` returns them).
    fn observe<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let b = lock(&self.inner)?;
        arrays_dict(py, b.observe(), self.s, self.n, self.k, false)
    }

    /// One decision step of every episode, `actions[e, i]` for aircraft `i` of episode `e`
    /// where it decides (other entries are not read). Returns the arrays `[E, N, ...]` and
    /// `episode_done[E]`; where an episode ended, the observations are the next one's first.
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, i64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        if actions.shape() != [self.s, self.n] {
            return Err(value_error(format!(
                "actions: shape {:?}, expected [{}, {}] (episodes, aircraft)",
                actions.shape(),
                self.s,
                self.n
            )));
        }
        let values = actions
            .as_slice()
            .map_err(|_| value_error("actions: must be a contiguous int64 array"))?
            .to_vec();
        let (s, n, k) = (self.s, self.n, self.k);
        let inner = &self.inner;
        let arrays = py.detach(|| -> PyResult<Arrays> {
            let mut b = lock(inner)?;
            let acts = actions_from(&values, "actions(flat)", |j| {
                b.steppers()[j / n].decides(j % n)
            })?;
            Ok(b.step(&acts))
        })?;
        arrays_dict(py, arrays, s, n, k, false)
    }

    /// Records of the episodes that ended since the last call, as JSON.
    fn take_finished_json(&self) -> PyResult<String> {
        to_json(&lock(&self.inner)?.take_finished())
    }

    /// Number of episodes stepped at once.
    #[getter]
    fn num(&self) -> usize {
        self.s
    }
}

/// Logits `[B, 3]` and values `[B]`.
type LogitsValues<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>);

/// A fleet policy: rule-based, random or PPOA2C, deciding for the aircraft of an episode.
#[pyclass(module = "skysep._skysep")]
struct Policy {
    inner: Mutex<Box<dyn SimPolicy>>,
    weights: Option<Arc<Ppoa2cWeights>>,
    name: String,
}

#[pymethods]
impl Policy {
    /// `kind` is `rule-based`, `random` or `ppoa2c` (with `weights`, a safetensors file from a
    /// `skysep train` run); `ppo_actions` greedy or sample; `rule_params` JSON of the
    /// rule-based thresholds.
    #[new]
    #[pyo3(signature = (kind, weights=None, ppo_actions="greedy", rule_params=None, seed=0))]
    fn new(
        kind: &str,
        weights: Option<std::path::PathBuf>,
        ppo_actions: &str,
        rule_params: Option<&str>,
        seed: u64,
    ) -> PyResult<Self> {
        let kind: PolicyKind = kind
            .parse()
            .map_err(|e: String| value_error(format!("kind: {e}")))?;
        let mut spec = PolicySpec::new(kind, "-");
        spec.checkpoint = weights;
        let w = load_weights(&spec, "weights")?;
        let mode = action_mode(ppo_actions)?;
        let mut p = spec
            .build(parse_rule_params(rule_params)?, w.as_ref(), mode)
            .map_err(|e| value_error(e.to_string()))?;
        p.reset(seed);
        Ok(Self {
            name: p.name().to_string(),
            inner: Mutex::new(p),
            weights: w,
        })
    }

    /// Its name: `rule-based`, `random` or `ppoa2c`.
    #[getter]
    fn name(&self) -> String {
        self.name.clone()
    }

    /// Reseeds its draws (random, and ppoa2c sampling).
    fn reset(&self, seed: u64) -> PyResult<()> {
        lock(&self.inner)?.reset(seed);
        Ok(())
    }

    /// Actions (0, 1, 2) for aircraft `ids` of `episode` as they stand now.
    fn act(&self, episode: &Episode, ids: Vec<usize>) -> PyResult<Vec<i64>> {
        let s = lock(&episode.inner)?;
        if let Some(&bad) = ids.iter().find(|&&i| i >= episode.n || !s.decides(i)) {
            return Err(value_error(format!(
                "ids: aircraft {bad} does not decide now (not flying, or its fleet has a fixed policy)"
            )));
        }
        let mut out = vec![Action::Hold; ids.len()];
        lock(&self.inner)?.act(s.env(), &ids, &mut out);
        Ok(out.iter().map(|a| a.index() as i64).collect())
    }

    /// Actions `[E, N]` for every deciding aircraft of `episodes` (of fleet `fleet` only, if
    /// given); 1 (hold) elsewhere.
    #[pyo3(signature = (episodes, fleet=None))]
    fn act_batch<'py>(
        &self,
        py: Python<'py>,
        episodes: &Episodes,
        fleet: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray2<i64>>> {
        let b = lock(&episodes.inner)?;
        let mut p = lock(&self.inner)?;
        let (s, n) = (episodes.s, episodes.n);
        let mut out = vec![Action::Hold.index() as i64; s * n];
        let mut ids = Vec::new();
        let mut acts = Vec::new();
        for (k, st) in b.steppers().iter().enumerate() {
            ids.clear();
            ids.extend((0..n).filter(|&i| {
                st.decides(i) && fleet.is_none_or(|f| st.env().aircraft()[i].fleet == f)
            }));
            acts.clear();
            acts.resize(ids.len(), Action::Hold);
            p.act(st.env(), &ids, &mut acts);
            for (&i, a) in ids.iter().zip(&acts) {
                out[k * n + i] = a.index() as i64;
            }
        }
        let arr = Array2::from_shape_vec((s, n), out)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok(arr.into_pyarray(py))
    }

    /// PPOA2C only: logits `[B, 3]` and values `[B]` for observation rows (ownship `[B, F]`,
    /// intruders `[B, K, F]`, mask `[B, K]` whose true entries come first in each row).
    fn forward<'py>(
        &self,
        py: Python<'py>,
        ownship: PyReadonlyArray2<'py, f32>,
        intruders: PyReadonlyArray3<'py, f32>,
        mask: PyReadonlyArray2<'py, bool>,
    ) -> PyResult<LogitsValues<'py>> {
        let w = self
            .weights
            .as_ref()
            .ok_or_else(|| value_error(format!("forward: `{}` has no network", self.name)))?;
        let (b, f) = (ownship.shape()[0], ownship.shape()[1]);
        let (ib, k, f2) = (
            intruders.shape()[0],
            intruders.shape()[1],
            intruders.shape()[2],
        );
        if f != FEATURES || f2 != FEATURES || ib != b || mask.shape() != [b, k] {
            return Err(value_error(format!(
                "forward: shapes ownship {:?}, intruders {:?}, mask {:?}; expected [B, {FEATURES}], [B, K, {FEATURES}], [B, K]",
                ownship.shape(),
                intruders.shape(),
                mask.shape()
            )));
        }
        let own = ownship.as_array();
        let intr = intruders.as_array();
        let m = mask.as_array();
        let mut rows_own = Vec::with_capacity(b);
        let mut rows_intr: Vec<Vec<[f32; FEATURES]>> = Vec::with_capacity(b);
        for r in 0..b {
            let row = m.row(r);
            let real = row.iter().take_while(|&&x| x).count();
            if row.iter().skip(real).any(|&x| x) {
                return Err(value_error(format!(
                    "mask[{r}]: real intruder slots must come first"
                )));
            }
            let mut o = [0.0f32; FEATURES];
            for (j, v) in o.iter_mut().enumerate() {
                *v = own[[r, j]];
            }
            rows_own.push(o);
            rows_intr.push(
                (0..real)
                    .map(|s| std::array::from_fn(|j| intr[[r, s, j]]))
                    .collect(),
            );
        }
        if rows_own
            .iter()
            .flatten()
            .chain(rows_intr.iter().flatten().flatten())
            .any(|v| !v.is_finite())
        {
            return Err(value_error("forward: observations must be finite"));
        }
        let mut ws = Default::default();
        let (mut logits, mut values) = (Vec::new(), Vec::new());
        w.forward_iter(
            &rows_own,
            rows_intr.iter().map(|r| r.as_slice()),
            &mut ws,
            &mut logits,
            &mut values,
        );
        let logits = Array2::from_shape_vec((b, ACTIONS), logits)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok((logits.into_pyarray(py), PyArray1::from_vec(py, values)))
    }
}

/// Runs `episodes` evaluation episodes (seeds as `skysep eval --seed SEED`) with one policy
/// spec per fleet and returns what `skysep eval` writes to summary.json, as JSON.
#[pyfunction]
#[allow(clippy::too_many_arguments)] // Python keyword arguments, each with a default
#[pyo3(signature = (fleets, episodes=100, seed=0, scenario=None, threads=None, ppo_actions="greedy", rule_params=None))]
fn evaluate_json(
    py: Python<'_>,
    fleets: Vec<String>,
    episodes: u64,
    seed: u64,
    scenario: Option<&Scenario>,
    threads: Option<usize>,
    ppo_actions: &str,
    rule_params: Option<&str>,
) -> PyResult<String> {
    let sc = match scenario {
        Some(s) => Arc::clone(&s.inner),
        None => Arc::new(skysep_sim::Scenario::frisco()),
    };
    if episodes == 0 || episodes > 10_000_000 {
        return Err(value_error(format!(
            "episodes: {episodes}; from 1 to 10000000"
        )));
    }
    let threads = match threads {
        Some(0) => return Err(value_error("threads: must be at least 1")),
        Some(t) => t.min(1024),
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let fl = Fleets::parse(&sc, Some(fleets.clone()), rule_params, ppo_actions)?;
    if let Some(f) = fl.specs.iter().position(Option::is_none) {
        return Err(value_error(format!(
            "fleets[{f}]: `{}` is a configuration; evaluate needs a policy spec KIND:CONFIG[@WEIGHTS]",
            fleets[f]
        )));
    }
    let specs: Vec<PolicySpec> = fl.specs.iter().flatten().cloned().collect();
    let setup = skysep_sim::setup::EpisodeSetup::new(Arc::clone(&sc), fl.rule).with_slots(
        &specs,
        &fl.weights,
        fl.mode,
    );
    let records = py
        .detach(|| skysep_sim::batch::evaluate(&setup, episodes, seed, threads, &mut |_| {}))
        .map_err(|e| value_error(format!("fleets: {e}")))?;
    let summary = Summary::of(&sc, &records);
    let meta = serde_json::json!({
        "scenario": sc.name,
        "policies": sc.fleets.iter().zip(&specs).map(|(f, p)| (f.name.clone(), p.to_string())).collect::<std::collections::BTreeMap<_, _>>(),
        "ppoa2c_actions": format!("{:?}", fl.mode).to_lowercase(),
        "episodes": episodes,
        "seed": seed,
        "rule_params": fl.rule,
        "skysep_version": env!("CARGO_PKG_VERSION"),
        "summary": summary,
        "table": summary.table_rows(),
    });
    to_json(&meta)
}

/// The extension module.
#[pymodule]
fn _skysep(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("FEATURES", FEATURES)?;
    m.add("ACTIONS", ACTIONS)?;
    m.add_class::<Scenario>()?;
    m.add_class::<Episode>()?;
    m.add_class::<Episodes>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(evaluate_json, m)?)?;
    Ok(())
}
