//! Updates, checkpoints and resume.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;

use skysep_learner::net::tensor_to_vec;
use skysep_learner::{Batch, PpoConfig, Trainer, load_checkpoint, save_checkpoint};
use skysep_sim::model::NetSpec;
use tch::Device;

fn batch(seed: u64) -> Batch {
    common::random_batch(seed, 12, 20..80, 4)
}

fn cfg() -> PpoConfig {
    PpoConfig {
        minibatch: 128,
        epochs: 2,
        lr: 1e-3,
        ..PpoConfig::default()
    }
}

#[test]
fn an_update_changes_weights_and_bumps_the_version() {
    tch::set_num_threads(1);
    let mut t = Trainer::new(NetSpec::default(), cfg(), 1, Device::Cpu);
    let before = tensor_to_vec(&t.net.flat);
    let s = t.update(&batch(1));
    assert_eq!(t.version, 1);
    assert!(
        s.samples > 0 && s.entropy > 1.0 && s.entropy <= 3f64.ln() + 1e-6,
        "{s:?}"
    );
    assert!(s.value_loss.is_finite() && s.policy_loss.is_finite());
    assert_ne!(before, tensor_to_vec(&t.net.flat));
}

#[test]
fn resumed_training_continues_bit_for_bit() {
    tch::set_num_threads(1);
    let dir = std::env::temp_dir().join(format!("skysep-ckpt-{}", std::process::id()));
    let path = dir.join("A.safetensors");
    let mut straight = Trainer::new(NetSpec::default(), cfg(), 7, Device::Cpu);
    straight.update(&batch(1));
    let labels = HashMap::from([("fleet".to_string(), "A".to_string())]);
    save_checkpoint(&straight, &labels, &path).unwrap();
    straight.update(&batch(2));

    let (mut resumed, meta) = load_checkpoint(&path, Device::Cpu).unwrap();
    assert_eq!(meta.version, 1);
    assert_eq!(meta.labels.get("fleet").map(String::as_str), Some("A"));
    assert!(
        !path.with_extension("tmp").exists(),
        "the temp file was renamed away"
    );
    resumed.update(&batch(2));
    assert_eq!(resumed.version, 2);
    assert_eq!(
        tensor_to_vec(&straight.net.flat),
        tensor_to_vec(&resumed.net.flat)
    );
    assert_eq!(
        tensor_to_vec(&straight.adam.m),
        tensor_to_vec(&resumed.adam.m)
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn corrupt_checkpoints_are_refused() {
    let dir = std::env::temp_dir().join(format!("skysep-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("junk.safetensors");
    std::fs::write(&p, b"junk").unwrap();
    assert!(
        load_checkpoint(&p, Device::Cpu)
            .unwrap_err()
            .to_string()
            .contains("junk.safetensors")
    );
    // Weights alone are not a checkpoint.
    let t = Trainer::new(NetSpec::default(), cfg(), 1, Device::Cpu);
    std::fs::write(&p, t.net.to_safetensors(0).unwrap()).unwrap();
    assert!(
        load_checkpoint(&p, Device::Cpu)
            .unwrap_err()
            .to_string()
            .contains("not a skysep learner checkpoint")
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_checkpoint_whose_weights_hold_a_nan_is_refused_naming_the_tensor() {
    use safetensors::{Dtype, SafeTensors, tensor::TensorView};
    let dir = std::env::temp_dir().join(format!("skysep-nan-{}", std::process::id()));
    let path = dir.join("A.safetensors");
    let t = Trainer::new(NetSpec::default(), cfg(), 1, Device::Cpu);
    save_checkpoint(&t, &HashMap::new(), &path).unwrap();
    // The same file (every tensor, the metadata) with one weight made NaN, as a bad disk or
    // a hand edit could leave it.
    let bytes = std::fs::read(&path).unwrap();
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.shape().to_vec(), v.data().to_vec()))
        .collect();
    let bad = data.iter_mut().find(|d| d.0 == "fc2.weight").unwrap();
    bad.2[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let views: Vec<(String, TensorView)> = data
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                TensorView::new(Dtype::F32, s.clone(), d).unwrap(),
            )
        })
        .collect();
    let edited = safetensors::serialize(views, meta.metadata().clone()).unwrap();
    std::fs::write(&path, edited).unwrap();
    let e = load_checkpoint(&path, Device::Cpu).unwrap_err().to_string();
    assert!(
        e.contains("A.safetensors") && e.contains("fc2.weight"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn binaries_link_libtorch_cuda_when_libtorch_has_it() {
    let lib = std::path::PathBuf::from(env!("SKYSEP_LIBTORCH_LIB"));
    if !lib.join("libtorch_cuda.so").exists() {
        // A CPU-only libtorch has nothing to link; on a GPU machine SKYSEP_REQUIRE_CUDA=1
        // makes that a failure instead of a pass.
        assert!(
            std::env::var("SKYSEP_REQUIRE_CUDA").as_deref() != Ok("1"),
            "SKYSEP_REQUIRE_CUDA=1 but {} has no libtorch_cuda.so",
            lib.display()
        );
        eprintln!(
            "SKIPPED: {} is a CPU-only libtorch; the CUDA link was not checked",
            lib.display()
        );
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new("readelf")
        .arg("-d")
        .arg(&exe)
        .output()
        .unwrap();
    let dynamic = String::from_utf8_lossy(&out.stdout);
    assert!(
        dynamic.contains("libtorch_cuda.so"),
        "libtorch_cuda.so is not a NEEDED entry of {}:\n{dynamic}",
        exe.display()
    );
    assert!(
        dynamic.contains(lib.to_str().unwrap()),
        "no rpath to {}",
        lib.display()
    );
}

#[test]
fn a_non_finite_update_is_skipped_and_leaves_the_weights_as_they_were() {
    tch::set_num_threads(1);
    for fused in [true, false] {
        let mut t = Trainer::new(NetSpec::default(), cfg(), 5, Device::Cpu);
        t.update(&batch(1));
        let (w, m, steps) = (
            tensor_to_vec(&t.net.flat),
            tensor_to_vec(&t.adam.m),
            t.adam.t,
        );
        // Finite but extreme rewards (what once turned 25,684 of a policy's weights into NaN).
        let mut bad = batch(2).transitions;
        bad.reward.iter_mut().for_each(|r| *r = 3e38);
        let bad = Batch::new(bad, &t.cfg);
        let s = if fused {
            t.update_fused(&bad)
        } else {
            t.update_autograd(&bad)
        };
        assert!(s.skipped, "fused={fused}: {s:?}");
        assert_eq!(t.version, 2, "the version still advances");
        assert_eq!(
            tensor_to_vec(&t.net.flat),
            w,
            "fused={fused}: weights changed"
        );
        assert_eq!(tensor_to_vec(&t.adam.m), m);
        assert_eq!(t.adam.t, steps);
        // Training goes on from the good weights.
        let s = t.update(&batch(3));
        assert!(!s.skipped && s.value_loss.is_finite());
        assert!(tensor_to_vec(&t.net.flat).iter().all(|x| x.is_finite()));
    }
}

#[test]
fn the_newest_good_of_the_kept_checkpoints_is_resumed_and_the_bad_one_reported() {
    use skysep_learner::checkpoint::older;
    use skysep_learner::{load_newest_good, save_rotating};
    tch::set_num_threads(1);
    let dir = std::env::temp_dir().join(format!("skysep-keep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("A.safetensors");
    let labels = HashMap::new();
    let mut t = Trainer::new(NetSpec::default(), cfg(), 9, Device::Cpu);
    for v in 0..4 {
        t.update(&batch(v));
        save_rotating(&t, &labels, &path, 3).unwrap();
    }
    // Three kept, newest first: versions 4, 3, 2; the fourth was removed.
    let versions: Vec<u64> = (0..3)
        .map(|k| {
            load_checkpoint(&older(&path, k), Device::Cpu)
                .unwrap()
                .1
                .version
        })
        .collect();
    assert_eq!(versions, vec![4, 3, 2]);
    assert!(!older(&path, 3).exists());
    // The newest is damaged (a torn copy, a disk error): the next one resumes, and says why.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let (r, c, used, skipped) = load_newest_good(&path, 3, Device::Cpu).unwrap().unwrap();
    assert_eq!((c.version, r.version, used), (3, 3, older(&path, 1)));
    assert_eq!(skipped.len(), 1);
    assert!(
        skipped[0].to_string().contains("A.safetensors"),
        "{}",
        skipped[0]
    );
    // None loads: an error listing each, not a silent fresh start.
    for k in 1..3 {
        std::fs::write(older(&path, k), b"garbage").unwrap();
    }
    assert_eq!(
        load_newest_good(&path, 3, Device::Cpu).unwrap_err().len(),
        3
    );
    assert!(
        load_newest_good(&dir.join("none.safetensors"), 3, Device::Cpu)
            .unwrap()
            .is_none()
    );
    // A trainer holding a non-finite value is never written over a good checkpoint.
    let _ = tch::no_grad(|| t.net.flat.get(0).fill_(f64::NAN));
    assert!(skysep_learner::save_checkpoint(&t, &labels, &path).is_err());
    assert_eq!(
        std::fs::read(&path).unwrap(),
        bytes[..bytes.len() / 2].to_vec()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn episode(seed: u64) -> skysep_sim::trajectory::Transitions {
    common::random_batch(seed, 10, 20..60, 4).transitions
}

#[test]
fn a_batch_of_k_episodes_trains_once_and_the_versions_count_episodes() {
    tch::set_num_threads(1);
    let c = PpoConfig {
        batch_episodes: 3,
        ..cfg()
    };
    let mut t = Trainer::new(NetSpec::default(), c, 5, Device::Cpu);
    let mut reference = Trainer::new(NetSpec::default(), c, 5, Device::Cpu);
    let before = tensor_to_vec(&t.net.flat);
    assert!(t.learn(episode(1)).is_none());
    assert!(t.learn(episode(2)).is_none());
    assert_eq!(t.version, 2);
    assert_eq!(
        tensor_to_vec(&t.net.flat),
        before,
        "held episodes change nothing"
    );
    let s = t.learn(episode(3)).unwrap();
    assert_eq!((t.version, s.episodes), (3, 3));
    let rows: usize = (1..=3).map(|e| episode(e).len()).sum();
    assert_eq!(s.samples, rows);
    assert!(t.pending.is_empty());
    // The same as one update of version 2 on the three episodes back to back.
    let mut all = skysep_sim::trajectory::Transitions::default();
    for e in 1..=3 {
        all.append_episode(&episode(e));
    }
    reference.version = 2;
    reference.update(&reference.prepare(all));
    assert_eq!(
        tensor_to_vec(&t.net.flat),
        tensor_to_vec(&reference.net.flat)
    );
}

#[test]
fn values_recomputed_under_the_acting_weights_are_the_recorded_ones() {
    use skysep_sim::model::FEATURES;
    use skysep_sim::policy::Ppoa2cWeights;
    tch::set_num_threads(1);
    let t = Trainer::new(NetSpec::default(), cfg(), 9, Device::Cpu);
    let w = Ppoa2cWeights::from_safetensors(&t.net.to_safetensors(0).unwrap()).unwrap();
    let mut tr = episode(4);
    let starts = tr.intruder_starts();
    let mut ws = skysep_sim::policy::ppoa2c::Workspace::default();
    for i in 0..tr.len() {
        let own: [f32; FEATURES] = std::array::from_fn(|k| tr.own[i * FEATURES + k]);
        let intr: Vec<[f32; FEATURES]> = (starts[i]..starts[i + 1])
            .map(|r| std::array::from_fn(|k| tr.intruders[r * FEATURES + k]))
            .collect();
        let (mut logits, mut values) = (Vec::new(), Vec::new());
        w.forward(&[own], &[&intr], &mut ws, &mut logits, &mut values);
        let lse = logits.iter().map(|z| z.exp()).sum::<f32>().ln();
        tr.logp[i] = logits[tr.actions[i] as usize] - lse;
        tr.value[i] = values[0];
    }
    let (value, logp) = t.evaluate(&tr);
    for i in 0..tr.len() {
        assert!((value[i] - tr.value[i]).abs() < 1e-5, "value of row {i}");
        assert!((logp[i] - tr.logp[i]).abs() < 1e-5, "logp of row {i}");
    }
    // So off-policy batches of fresh experience equal the on-policy batch: weights ≈ 1,
    // GAE on the same values, V-trace on it too.
    for off in [
        skysep_learner::OffPolicy::Recompute,
        skysep_learner::OffPolicy::Vtrace,
    ] {
        let c = PpoConfig {
            off_policy: off,
            ..cfg()
        };
        let on = Batch::new(tr.clone(), &c);
        let b = Batch::off_policy(tr.clone(), value.clone(), logp.clone(), &c);
        assert!(b.weight.iter().all(|w| (w - 1.0).abs() < 1e-4), "{off:?}");
        assert!(
            on.ret.iter().zip(&b.ret).all(|(x, y)| (x - y).abs() < 1e-4),
            "{off:?} returns"
        );
    }
}
