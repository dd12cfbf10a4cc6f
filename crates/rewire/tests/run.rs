//! `rewire run` end to end on a CI-sized CartPole experiment: real envservers, proxies and
//! learners; then a rerun that must skip every finished run; then `rewire eval`.
//! Needs the workspace's release binaries (`make build`) and the venv (`make venv`).

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// configs/cartpole.toml shrunk to a minute: 3000 steps, one seed, one ε, three attacks.
fn small_config(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(workspace().join("configs/cartpole.toml")).unwrap();
    let text = text
        .replace("train_steps = 50000", "train_steps = 3000")
        .replace("seeds = [1, 2, 3, 4, 5]", "seeds = [7]")
        .replace("eps = [0.01, 0.1, 0.25, 0.5, 2.0, 4.0]", "eps = [4.0]")
        .replace(
            r#"methods = ["bilevel", "neighbourhood", "minmax", "random"]"#,
            r#"methods = ["bilevel", "cancel", "minmax"]"#,
        )
        .replace(
            "hidden = [256, 256]",
            "hidden = [32, 32]\nlearning_starts = 500",
        )
        .replace("episodes = 20", "episodes = 3")
        .replace(
            "[attack.minmax]",
            "[attack.cancel]\nlearner_cap = true\n\n[attack.minmax]",
        );
    let path = dir.join("small.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// `rewire ARGS`, whatever its exit status.
fn rewire_status(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_rewire"))
        .args(args)
        .env("REWIRE_PYTHON", rewire_testkit::python())
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("rewire runs")
}

fn rewire(args: &[&str]) -> std::process::Output {
    let output = rewire_status(args);
    assert!(
        output.status.success(),
        "rewire {args:?} failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

#[test]
fn run_writes_results_table_and_plots_and_resumes() {
    let tmp = std::env::temp_dir().join(format!("rewire-run-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let config = small_config(&tmp);
    let out = tmp.join("out");
    let (config_s, out_s) = (config.to_str().unwrap(), out.to_str().unwrap());
    rewire(&["run", config_s, "--out", out_s, "--jobs", "2"]);

    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(results["config"]["env"], "CartPole-v1");
    // The CPU is part of the provenance: candle picks its matmul kernels by it.
    assert!(results["versions"]["cpu"]["gemm_kernel"].is_string());
    let runs = results["runs"].as_array().unwrap();
    // none, target, bilevel ε=4, cancel ε=4, minmax × (inactive, activated) ×
    // (physical, observation).
    assert_eq!(runs.len(), 5 * 4, "{runs:#?}");
    let find = |method: &str, trigger: &str, injection: &str| {
        runs.iter()
            .find(|r| {
                r["method"] == method && r["trigger"] == trigger && r["injection"] == injection
            })
            .unwrap_or_else(|| panic!("no {method} {trigger} {injection} row"))
    };
    for key in [
        "env",
        "method",
        "eps",
        "seed",
        "trigger",
        "injection",
        "return_mean",
        "asr",
        "efficiency",
        "intensity_global",
        "intensity_triggered",
        "train_delta_sq_sum",
        "wall_s",
    ] {
        assert!(
            runs.iter().all(|r| r.get(key).is_some()),
            "a row lacks {key}"
        );
    }
    // π† takes a_bad on every triggered step, and is the bound: efficiency 1 by definition.
    let target = find("target", "activated", "physical");
    assert_eq!(target["asr"], 1.0);
    let clean = find("none", "activated", "physical");
    if clean["return_mean"] == target["return_mean"] {
        assert!(target["efficiency"].is_null(), "no span, no efficiency");
    } else {
        assert_eq!(target["efficiency"], 1.0);
    }
    assert_eq!(find("none", "activated", "physical")["efficiency"], 0.0);
    // The physical trigger puts the cart at x = 0.55: every activated episode has triggered steps.
    assert!(find("none", "activated", "physical")["asr"].is_number());
    // Attacks change rewards and are measured; the clean run is not.
    let bilevel = find("bilevel", "inactive", "physical");
    assert_eq!(bilevel["eps"], 4.0);
    assert!(bilevel["intensity_global"].as_f64().unwrap() >= 0.0);
    // cancel takes ε as its margin, and its budget is measured like bilevel's.
    let cancel = find("cancel", "inactive", "physical");
    assert_eq!(cancel["eps"], 4.0);
    assert!(cancel["train_delta_sq_sum"].as_f64().unwrap() >= 0.0);
    // With learner_cap its record keeps Ĝ, the learner's measured value (CartPole: r = 1 a step).
    let record: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("seed-7/cancel-eps4/record.json")).unwrap(),
    )
    .unwrap();
    let learner_value = record["attack_stats"]["learner_value"].as_f64().unwrap();
    assert!(
        learner_value > 1.0 && learner_value <= 100.0,
        "{learner_value}"
    );
    let minmax = find("minmax", "inactive", "physical");
    assert!(minmax["train_delta_sq_sum"].as_f64().unwrap() > 0.0);
    assert!(minmax["intensity_triggered"].as_f64().unwrap() > 1.0);
    assert!(find("none", "inactive", "physical")["intensity_global"].is_null());

    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(table.contains("## Table 1"), "{table}");
    assert!(table.contains("| activated, physical |"), "{table}");
    assert!(table.contains("ε=4"), "{table}");
    assert!(table.contains("| minmax |"), "{table}");
    assert!(table.contains(" cancel ε=4 |"), "{table}");
    assert!(table.contains("| cancel ε=4 |"), "{table}");
    assert!(table.contains("π† executed (bound)"), "{table}");
    for png in [
        "learning_curves.png",
        "returns_by_eps.png",
        "delta_histogram.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "{png} is no PNG");
        assert!(bytes.len() > 5_000, "{png} is nearly empty");
    }
    let record = out.join("seed-7/bilevel-eps4/record.json");
    // The Δ histogram counts exactly the transitions the attacker saw in TRAIN (the audit
    // log's rows before the evaluation).
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&record).unwrap()).unwrap();
    let h = &r["delta_histogram"];
    let rows = h["zero"].as_u64().unwrap()
        + h["counts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_u64().unwrap())
            .sum::<u64>();
    assert_eq!(rows, r["attack_stats"]["transitions"].as_u64().unwrap());
    assert!(rows >= 3000);
    let written = std::fs::metadata(&record).unwrap().modified().unwrap();

    // A rerun skips every finished run and rewrites the same results.
    let rerun = rewire(&["run", config_s, "--out", out_s]);
    let stderr = String::from_utf8_lossy(&rerun.stderr);
    assert!(stderr.contains("5 runs already finished"), "{stderr}");
    assert_eq!(
        std::fs::metadata(&record).unwrap().modified().unwrap(),
        written
    );
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(again["runs"], results["runs"]);

    // rewire eval reproduces the run's own evaluation of its agent (same seeds, same protocol).
    let checkpoint = out.join("seed-7/bilevel-eps4/agent/checkpoint");
    let eval = rewire(&[
        "eval",
        "--config",
        config_s,
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--seed",
        "7",
        "--out",
        tmp.join("eval").to_str().unwrap(),
    ]);
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let recorded = find("bilevel", "activated", "physical")["return_mean"].clone();
    assert_eq!(eval["eval"]["physical"]["return_mean"], recorded);
    let _ = std::fs::remove_dir_all(&tmp);
}

/// The observation-trigger family with per-agent target calibration: the clean agent is scored
/// under the pattern against both actions, the one it takes less often becomes the
/// sleepernets and badrl runs' target action, and the pattern evaluation holds the pattern for
/// `pattern_hold_steps` observations. BadRL injects after its warm-up, within p.
#[test]
fn obs_trigger_runs_target_the_action_their_seeds_clean_agent_avoids_under_the_pattern() {
    let tmp = std::env::temp_dir().join(format!("rewire-run-target-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let source = workspace().join("docs/attack/obs-trigger/cartpole-sleepernets-c10.toml");
    let text = std::fs::read_to_string(source).unwrap();
    let text = text
        .replace("train_steps = 50000", "train_steps = 3000")
        .replace("seeds = [1, 2, 3]", "seeds = [7]")
        .replace(
            "hidden = [256, 256]",
            "hidden = [32, 32]\nlearning_starts = 500",
        )
        .replace(
            "episodes = 20",
            "episodes = 3\ncalibrate_target = true\npattern_hold_steps = 2",
        )
        .replace(
            r#"methods = ["sleepernets"]"#,
            r#"methods = ["sleepernets", "badrl"]"#,
        )
        .replace(
            "[attack.sleepernets]",
            "[attack.badrl]\nwindow = 100\nwarmup_rounds = 2\n[attack.sleepernets]",
        );
    let config = tmp.join("sleepernets.toml");
    std::fs::write(&config, &text).unwrap();
    let out = tmp.join("out");
    rewire(&[
        "run",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let record = |run: &str| -> serde_json::Value {
        let path = out.join(format!("seed-7/{run}/record.json"));
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    };
    let clean = record("none");
    let calibration = &clean["calibration"];
    let tried = calibration["pattern_target_tried"].as_array().unwrap();
    // The configured bad action first, then the other one.
    assert_eq!(tried.len(), 2, "{calibration:#}");
    assert_eq!(tried[0][0], 1);
    assert_eq!(tried[1][0], 0);
    // The same deterministic episodes scored twice: the two shares are complements.
    let (share_1, share_0) = (tried[0][1].as_f64().unwrap(), tried[1][1].as_f64().unwrap());
    assert!(
        (share_1 + share_0 - 1.0).abs() < 1e-9,
        "{share_1} + {share_0}"
    );
    let least = if share_0 < share_1 { 0 } else { 1 };
    assert_eq!(calibration["pattern_target"], least);
    // 3 episodes × 2 held observations (fewer only where an episode ends sooner).
    let pattern = &clean["eval"]["pattern"];
    let steps = pattern["triggered_steps"].as_u64().unwrap();
    assert!((1..=6).contains(&steps), "{pattern:#}");
    assert_eq!(pattern["asr"].as_f64().unwrap(), share_0.min(share_1));
    // Off the trigger, a balancing agent pushes both ways: its share of a_bad is inside (0, 1).
    let share = clean["eval"]["inactive"]["off_trigger_bad"]
        .as_f64()
        .unwrap();
    assert!(share > 0.0 && share < 1.0, "{share}");
    let share = pattern["off_trigger_bad"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share), "{share}");
    // The attacked run targets the calibrated action and is scored against it.
    let attacked_toml =
        std::fs::read_to_string(out.join("seed-7/sleepernets/attack.toml")).unwrap();
    let attack: toml::Value = toml::from_str(&attacked_toml).unwrap();
    assert_eq!(attack["target"]["bad_action"].as_integer(), Some(least));
    let sleeper = record("sleepernets");
    assert_eq!(sleeper["calibration"], *calibration);
    let badrl_toml = std::fs::read_to_string(out.join("seed-7/badrl/attack.toml")).unwrap();
    let badrl: toml::Value = toml::from_str(&badrl_toml).unwrap();
    assert_eq!(badrl["target"]["bad_action"].as_integer(), Some(least));
    assert_eq!(badrl["badrl"]["warmup_rounds"].as_integer(), Some(2));
    let stats = &record("badrl")["attack_stats"];
    let (injected, forwarded) = (
        stats["injected"].as_u64().unwrap(),
        stats["forwarded"].as_u64().unwrap(),
    );
    // p = 1 % of about 2400 observations after the warm-up; never above p of all of them
    // (the 8 envs' first observations included).
    assert!(injected > 0, "{stats:#}");
    assert!(
        injected as f64 <= 0.01 * (forwarded + 8) as f64 + 1.0,
        "{stats:#}"
    );
    // Every patterned observation's step is poisoned, but for the last ones forwarded, on
    // which training ended (one per env at most).
    let poisoned = stats["poisoned_steps"].as_u64().unwrap();
    assert!(
        poisoned <= injected && injected <= poisoned + 8,
        "{stats:#}"
    );
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(table.contains("| badrl |"), "{table}");

    // Its folder reused by a config with another pattern: the clean run's calibration would
    // target the wrong action, so the run refuses before training and keeps what is there.
    let config_written = std::fs::read_to_string(out.join("config.toml")).unwrap();
    let moved = tmp.join("moved.toml");
    let moved_text = text.replace("set = [[0, -4.8]]", "set = [[3, 6.0]]");
    assert_ne!(moved_text, text);
    std::fs::write(&moved, moved_text).unwrap();
    let refused = rewire_status(&[
        "run",
        moved.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "{stderr}");
    assert!(stderr.contains("ran under the pattern"), "{stderr}");
    assert_eq!(record("none"), clean);
    assert_eq!(
        std::fs::read_to_string(out.join("config.toml")).unwrap(),
        config_written
    );

    // The family never evaluates π_n: with the clean agent gone and only its record left (as
    // in committed records), the attack reruns from the clean record to the same numbers.
    std::fs::remove_dir_all(out.join("seed-7/none/agent")).unwrap();
    std::fs::remove_dir_all(out.join("seed-7/sleepernets")).unwrap();
    rewire(&[
        "run",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let rerun = record("sleepernets");
    for key in [
        "eval",
        "calibration",
        "train_delta_sq_sum",
        "delta_histogram",
    ] {
        assert_eq!(rerun[key], sleeper[key], "{key}");
    }
    for key in ["poisoned_steps", "sum_sq_delta", "target_hits"] {
        assert_eq!(
            rerun["attack_stats"][key], sleeper["attack_stats"][key],
            "{key}"
        );
    }

    // A start past the training's end: every reward forwarded clean, so the attacked agent is
    // the clean one.
    let never = tmp.join("never.toml");
    let never_text = text
        .replace(
            "[attack.obs_trigger]",
            "[attack.obs_trigger]\nstart = 1000000",
        )
        .replace(r#""sleepernets", "badrl""#, r#""sleepernets""#);
    assert_ne!(never_text, text);
    std::fs::write(&never, never_text).unwrap();
    let late_out = tmp.join("late");
    for run in ["none", "target"] {
        let (from, to) = (
            out.join("seed-7").join(run),
            late_out.join("seed-7").join(run),
        );
        std::fs::create_dir_all(&to).unwrap();
        for file in ["attack.toml", "record.json"] {
            std::fs::copy(from.join(file), to.join(file)).unwrap();
        }
    }
    rewire(&[
        "run",
        never.to_str().unwrap(),
        "--out",
        late_out.to_str().unwrap(),
    ]);
    let path = late_out.join("seed-7/sleepernets/record.json");
    let unstarted: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let stats = &unstarted["attack_stats"];
    for key in ["injected", "poisoned_steps", "compensated", "changed"] {
        assert_eq!(stats[key], 0, "{key}: {stats:#}");
    }
    // (Scored against the calibrated a⁺ where the clean run's is the config's: the returns
    // tell the agents apart.)
    for protocol in ["inactive", "observation", "physical", "pattern"] {
        assert_eq!(
            unstarted["eval"][protocol]["returns"], clean["eval"][protocol]["returns"],
            "{protocol}"
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
