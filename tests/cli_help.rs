//! The command line speaks one language: every subcommand's `--help` (of the built binary) is read
//! and the names the subcommands share are checked — durations carry their unit instead of a `-s` /
//! `-ms` flag suffix, every client command takes `--addr` from `LANET_ADDR`, `--json` is a flag
//! wherever it exists (`--json-out FILE` for a file), `--threads` wherever a model runs,
//! `--synthetic N` wherever synthetic scenes are made.

use std::collections::BTreeMap;
use std::process::Command;

/// One flag as `--help` shows it.
#[derive(Debug)]
struct Flag {
    /// `<VALUE>` name, `None` for a flag without a value.
    value: Option<String>,
    /// `[env: NAME…]`.
    env: Option<String>,
}

fn lanet(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lanet"))
        .args(args)
        .env_remove("LANET_ADDR")
        .output()
        .expect("the lanet binary runs")
}

fn help(path: &[&str]) -> String {
    let mut args = path.to_vec();
    args.push("--help");
    let out = lanet(&args);
    assert!(out.status.success(), "lanet {path:?} --help failed");
    String::from_utf8(out.stdout).expect("help is UTF-8")
}

/// The names under a help text's `Commands:` heading (without `help`).
fn subcommands(text: &str) -> Vec<String> {
    text.lines()
        .skip_while(|l| *l != "Commands:")
        .skip(1)
        .take_while(|l| !l.is_empty())
        .filter_map(|l| l.split_whitespace().next())
        .filter(|name| *name != "help")
        .map(str::to_string)
        .collect()
}

/// The `--long` flags of a help text with their value names and variables.
fn flags(text: &str) -> BTreeMap<String, Flag> {
    let mut flags = BTreeMap::new();
    let mut current: Option<String> = None;
    for line in text.lines() {
        let trimmed = line.trim_start();
        let indent = line.len() - trimmed.len();
        let spec = trimmed.strip_prefix("-").and_then(|_| {
            let at = trimmed.find("--")?;
            // `-c, --concurrency <N>` or `--addr <ADDR>`: flag lines are indented by 2 to 6.
            (indent <= 6).then(|| &trimmed[at + 2..])
        });
        if let Some(spec) = spec {
            let mut words = spec.split_whitespace();
            let name = words.next().expect("a flag name").to_string();
            let value = words
                .next()
                .filter(|w| w.starts_with('<'))
                .map(|w| w.trim_matches(|c| c == '<' || c == '>').to_string());
            flags.insert(name.clone(), Flag { value, env: None });
            current = Some(name);
        }
        if let (Some(name), Some(at)) = (&current, line.find("[env: ")) {
            let rest = &line[at + 6..];
            let end = rest.find(['=', ']']).unwrap_or(rest.len());
            flags.get_mut(name).expect("the flag was inserted").env = Some(rest[..end].to_string());
        }
    }
    flags
}

/// Every subcommand path (`["serve"]`, `["import", "qcnet"]`, …) with its flags.
fn every_subcommand() -> BTreeMap<String, BTreeMap<String, Flag>> {
    let mut found = BTreeMap::new();
    let mut todo: Vec<Vec<String>> = subcommands(&help(&[]))
        .into_iter()
        .map(|c| vec![c])
        .collect();
    while let Some(path) = todo.pop() {
        let args: Vec<&str> = path.iter().map(String::as_str).collect();
        let text = help(&args);
        for sub in subcommands(&text) {
            let mut deeper = path.clone();
            deeper.push(sub);
            todo.push(deeper);
        }
        found.insert(path.join(" "), flags(&text));
    }
    found
}

#[test]
fn the_help_walk_sees_every_subcommand_and_its_flags() {
    let all = every_subcommand();
    for name in [
        "serve",
        "health",
        "predict",
        "loadtest",
        "record",
        "synth",
        "render",
        "inspect",
        "train",
        "eval",
        "bench",
        "import qcnet",
    ] {
        assert!(all.contains_key(name), "no subcommand {name:?} in {all:?}");
    }
    let serve = &all["serve"];
    assert!(serve.len() > 20, "serve's flags were not read: {serve:?}");
    assert_eq!(
        serve["max-batch-scenes"].env.as_deref(),
        Some("LANET_MAX_BATCH_SCENES")
    );
    assert!(all["inspect"]["stats"].value.is_none());
}

#[test]
fn durations_take_a_unit_instead_of_a_suffixed_flag_name() {
    for (command, flags) in every_subcommand() {
        for (name, flag) in &flags {
            for suffix in ["-s", "-ms", "-secs", "-seconds", "-millis"] {
                assert!(
                    !name.ends_with(suffix),
                    "lanet {command} --{name}: a duration flag takes its unit in the value (30s, 500ms)"
                );
            }
            if let Some(env) = &flag.env {
                assert!(
                    !env.ends_with("_S") && !env.ends_with("_MS"),
                    "lanet {command} --{name}: variable {env} names a unit"
                );
            }
            let is_duration = ["timeout", "grace", "wait", "backoff", "duration"]
                .iter()
                .any(|w| name.ends_with(w))
                || name == "warmup";
            if is_duration {
                assert_eq!(
                    flag.value.as_deref(),
                    Some("DURATION"),
                    "lanet {command} --{name} is a duration"
                );
            }
        }
    }
}

#[test]
fn every_client_command_and_the_server_take_addr_from_lanet_addr() {
    let all = every_subcommand();
    for command in ["serve", "health", "predict", "loadtest"] {
        let addr = all[command]
            .get("addr")
            .unwrap_or_else(|| panic!("lanet {command} has no --addr"));
        assert_eq!(
            addr.env.as_deref(),
            Some("LANET_ADDR"),
            "lanet {command} --addr"
        );
    }
    for (command, flags) in &all {
        for (name, flag) in flags {
            if let Some(env) = &flag.env {
                assert!(
                    !env.ends_with("_ADDR") || env == &format!("LANET_{}", name.to_uppercase().replace('-', "_")),
                    "lanet {command} --{name} reads {env}: an address variable is named after its flag"
                );
            }
        }
    }
}

#[test]
fn json_is_a_flag_everywhere_and_json_out_names_a_file() {
    let all = every_subcommand();
    for command in ["inspect", "predict", "eval", "loadtest"] {
        assert!(
            all[command].contains_key("json"),
            "lanet {command} has no --json"
        );
    }
    for command in ["eval", "loadtest"] {
        assert_eq!(
            all[command]["json-out"].value.as_deref(),
            Some("FILE"),
            "lanet {command} --json-out"
        );
    }
    for (command, flags) in &all {
        if let Some(json) = flags.get("json") {
            assert!(
                json.value.is_none(),
                "lanet {command} --json takes a value ({:?}): it is a flag (JSON on stdout), \
                 --json-out FILE writes a file",
                json.value
            );
        }
    }
}

#[test]
fn threads_and_synthetic_scene_counts_have_one_name() {
    let all = every_subcommand();
    for command in ["serve", "train", "eval", "bench", "render"] {
        let threads = all[command]
            .get("threads")
            .unwrap_or_else(|| panic!("lanet {command} has no --threads"));
        assert_eq!(
            threads.value.as_deref(),
            Some("N"),
            "lanet {command} --threads"
        );
    }
    for command in ["eval", "loadtest", "record", "synth"] {
        let synthetic = all[command]
            .get("synthetic")
            .unwrap_or_else(|| panic!("lanet {command} has no --synthetic"));
        assert_eq!(synthetic.value.as_deref(), Some("N"));
        assert!(all[command].contains_key("seed"), "lanet {command} --seed");
    }
    for (command, flags) in &all {
        for old in ["synth", "count", "threads-per-worker", "val-count"] {
            assert!(
                !flags.contains_key(old),
                "lanet {command} --{old}: one name per idea"
            );
        }
    }
}

#[test]
fn renamed_variables_and_bare_durations_are_refused_by_name() {
    let out = Command::new(env!("CARGO_BIN_EXE_lanet"))
        .args(["health", "--addr", "127.0.0.1:1"])
        .env("LANET_HEALTH_ADDR", "127.0.0.1:1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("LANET_HEALTH_ADDR") && stderr.contains("LANET_ADDR"),
        "{stderr}"
    );
    let out = lanet(&["health", "--addr", "127.0.0.1:1", "--timeout", "3"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("--timeout") && stderr.contains("no unit"),
        "{stderr}"
    );
    // Deprecated spellings kept as hidden aliases still parse.
    let dir = tempfile::tempdir().unwrap();
    let out = lanet(&[
        "synth",
        "--out",
        dir.path().to_str().unwrap(),
        "--count",
        "1",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

/// `record`, `inspect --stats` and `eval --av2` find the scenario folders of a path the same way: the
/// folder itself, or its sub-folders; a file is refused by name.
#[test]
fn a_folder_of_scenarios_is_read_alike_by_every_command() {
    let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/av2/scenarios");
    let count = std::fs::read_dir(fixtures)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().is_dir())
        .count();
    assert!(count >= 2, "{fixtures}: too few scenario folders");
    let out = tempfile::tempdir().unwrap();
    let recorded = lanet(&[
        "record",
        "--out",
        out.path().to_str().unwrap(),
        "--av2",
        fixtures,
    ]);
    assert!(
        recorded.status.success(),
        "{}",
        String::from_utf8_lossy(&recorded.stderr)
    );
    assert_eq!(std::fs::read_dir(out.path()).unwrap().count(), count);
    let stats = lanet(&["inspect", "--stats", "--json", fixtures]);
    assert!(
        stats.status.success(),
        "{}",
        String::from_utf8_lossy(&stats.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&stats.stdout).unwrap();
    assert!(json.is_object(), "{json}");
    let file = concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml");
    for args in [
        vec![
            "record",
            "--out",
            out.path().to_str().unwrap(),
            "--av2",
            file,
        ],
        vec!["inspect", "--stats", file],
        vec!["eval", "--av2", file],
    ] {
        let refused = lanet(&args);
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(!refused.status.success(), "{args:?} accepted a file");
        assert!(
            stderr.contains("Cargo.toml: not a folder"),
            "{args:?}: {stderr}"
        );
    }
}
