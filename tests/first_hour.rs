//! What a newcomer trips over (issue 15): every case runs the binary and checks the exit code
//! and the message a user reads.

mod common;
use common::*;

fn s(p: &std::path::Path) -> &str {
    p.to_str().unwrap()
}

fn mini() -> std::path::PathBuf {
    fixture("mini_D")
}

/// `calvin-tool CMD fixtures/mini_D REST...` in `cwd`.
fn on_mini(cmd: &str, rest: &[&str], cwd: &std::path::Path) -> Run {
    let m = mini();
    let mut args = vec![cmd, s(&m)];
    args.extend_from_slice(rest);
    run(&args, cwd)
}

#[test]
fn split_rejects_n_below_one_with_a_plain_message() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    for n in ["0", "-1", "two"] {
        let r = on_mini("split", &["--out", "o", "--n", n], tmp.path());
        assert_eq!(r.code, 2, "{n}: {}", r.stderr);
        assert!(r.stderr.contains("must be"), "{n}: {}", r.stderr);
        assert!(!r.stderr.contains("'-- -1'"), "{}", r.stderr);
    }
    assert!(!tmp.path().join("o").exists());
}

#[test]
fn split_says_where_its_window_ids_come_from_and_checks_existing_windows() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = on_mini(
        "split",
        &["--out", "o", "--n", "1", "--allow-short"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr
            .contains("window ids are rows of the labeled.npy that `calvin-tool windows"),
        "{}",
        r.stderr
    );
    let r = on_mini(
        "windows",
        &["--out", "o", "--unlabeled-len", "32", "--quiet"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let r = on_mini(
        "split",
        &["--out", "o", "--n", "1", "--allow-short", "--force"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr
            .contains("window ids are rows of o/windows/training/labeled.npy"),
        "{}",
        r.stderr
    );
    // windows of another selection in OUT: a mismatch, said before anything is written
    let other = tmp.path().join("other");
    let r = on_mini(
        "windows",
        &[
            "--out",
            s(&other),
            "--unlabeled-len",
            "32",
            "--quiet",
            "--splits",
            "validation",
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let r = on_mini(
        "split",
        &["--out", s(&other), "--n", "1", "--allow-short"],
        tmp.path(),
    );
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert!(
        r.stderr
            .contains("run windows and split on the same DATASET"),
        "{}",
        r.stderr
    );
    assert!(!other.join("splits").exists());
}

#[test]
fn split_lists_a_few_short_tasks_not_all() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = on_mini("split", &["--out", "o", "--n", "4"], tmp.path());
    assert_eq!(r.code, 2);
    let line = r.stderr.lines().next().unwrap();
    assert!(
        line.contains("N=4: ") && line.contains("of 34 tasks short"),
        "{line}"
    );
    assert!(line.contains(" more)"), "{line}");
    assert!(line.len() < 400, "{line}");
    let r = on_mini(
        "split",
        &["--out", "o", "--n", "4", "--allow-short"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let doc: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("o/splits/fewshot_n4_seed0.json")).unwrap(),
    )
    .unwrap();
    let short = doc["short_tasks"].as_array().unwrap();
    assert!(short.len() > 3, "the JSON keeps the full list");
    let first = &doc["windows"][0];
    for k in [
        "window_id",
        "annotation",
        "task",
        "task_id",
        "episode",
        "indx_start",
        "indx_end",
        "rank",
    ] {
        assert!(first.get(k).is_some(), "{k} in {first}");
    }
    assert!(first.get("first_frame").is_none());
}

#[test]
fn fewshot_parquet_has_the_episode_column_of_its_json_twin() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = on_mini(
        "split",
        &["--out", "o", "--n", "1", "--allow-short"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let f = std::fs::File::open(tmp.path().join("o/splits/fewshot_n1_seed0.parquet")).unwrap();
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
    let names: Vec<String> = b
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    assert_eq!(
        names,
        [
            "window_id",
            "annotation",
            "task",
            "task_id",
            "episode",
            "rank"
        ]
    );
    let batch = b.build().unwrap().next().unwrap().unwrap();
    let ep = batch
        .column_by_name("episode")
        .unwrap()
        .as_any()
        .downcast_ref::<arrow::array::Int64Array>()
        .unwrap();
    let doc: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("o/splits/fewshot_n1_seed0.json")).unwrap(),
    )
    .unwrap();
    for (i, w) in doc["windows"].as_array().unwrap().iter().enumerate() {
        assert_eq!(Some(ep.value(i)), w["episode"].as_i64());
    }
}

#[test]
fn dump_needs_one_split_for_an_episode_and_an_episode_that_exists() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = on_mini("dump", &["--episode", "0"], tmp.path());
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("add --split training"), "{}", r.stderr);
    let r = on_mini(
        "dump",
        &["--episode", "5", "--split", "training"],
        tmp.path(),
    );
    assert_eq!(r.code, 2);
    assert!(
        r.stderr
            .contains("no episode 5 in training (it has 3 episodes: 0 to 2)"),
        "{}",
        r.stderr
    );
    let r = on_mini(
        "dump",
        &["--episode", "0", "--split", "validation"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert_eq!(r.stdout.lines().count(), 70);
    assert!(r
        .stdout
        .lines()
        .all(|l| l.contains("\"split\":\"validation\"")));
}

#[test]
fn windows_refuses_an_empty_tensor_unless_allowed() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = on_mini("windows", &["--out", "o"], tmp.path());
    assert_eq!(r.code, 2);
    assert!(
        r.stderr
            .contains("is as long as --unlabeled-len 1024 (the longest has 80 frames)")
            && r.stderr.contains("--allow-empty"),
        "{}",
        r.stderr
    );
    assert!(!tmp.path().join("o").exists());
    let r = on_mini(
        "windows",
        &["--out", "o", "--allow-empty", "--quiet"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let npy = std::fs::read(tmp.path().join("o/windows/training/unlabeled.npy")).unwrap();
    assert!(String::from_utf8_lossy(&npy[..128]).contains("'shape': (0, 1024, 36)"));
}

#[test]
fn a_misspelled_path_or_a_frame_file_points_the_right_way() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    for cmd in ["info", "validate", "convert", "windows", "stats", "dump"] {
        let mut args = vec![cmd, "fixtures/mini_DD"];
        if matches!(cmd, "convert" | "windows" | "stats") {
            args.extend(["--out", "o"]);
        }
        let r = run(&args, &repo());
        assert_eq!(r.code, 2, "{cmd}");
        assert!(
            r.stderr.contains("fixtures/mini_DD: does not exist"),
            "{cmd}: {}",
            r.stderr
        );
    }
    let frame = mini().join("training/episode_0000070.npz");
    let r = run(&["info", s(&frame)], tmp.path());
    assert_eq!(r.code, 2);
    assert!(
        r.stderr
            .contains("is one frame of a split: give its folder")
            && r.stderr.contains("mini_D/training)"),
        "{}",
        r.stderr
    );
}

#[test]
fn stats_defaults_to_the_split_a_folder_is() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let val = mini().join("validation");
    let r = run(&["stats", s(&val), "--out", "o", "--quiet"], tmp.path());
    assert_eq!(r.code, 0, "{}", r.stderr);
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("o/stats.json")).unwrap())
            .unwrap();
    assert_eq!(doc["split"], "validation");
    assert_eq!(doc["frames"], 140);
    let r = run(
        &["stats", s(&val), "--out", "p", "--split", "training"],
        tmp.path(),
    );
    assert_eq!(r.code, 2);
    assert!(
        r.stderr
            .contains("no split \"training\" here (it has validation; choose one with --split)"),
        "{}",
        r.stderr
    );
}

#[test]
fn every_flag_has_help_and_dataset_says_what_it_takes() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let takes_dataset = [
        "info", "validate", "convert", "dump", "windows", "stats", "split",
    ];
    for sub in takes_dataset.iter().chain(&["merge", "report", "schema"]) {
        let r = run(&[sub, "--help"], tmp.path());
        assert_eq!(r.code, 0);
        assert!(
            !takes_dataset.contains(sub)
                || (r.stdout.contains("our Parquet output") && r.stdout.contains("our MCAP")),
            "{sub}: {}",
            r.stdout
        );
        // Every option has a description: after its name, or on the next (indented) line; a
        // bare "[default: ...]" or "[possible values: ...]" is not one.
        let described = |d: &str| {
            let d = d.trim();
            !d.is_empty() && !d.starts_with('[') && !d.starts_with("Possible values:")
        };
        let lines: Vec<&str> = r.stdout.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            let t = line.trim_start();
            if !t.starts_with('-') || t.starts_with("- ") {
                continue;
            }
            let same = t.split_once("  ").is_some_and(|(_, d)| described(d));
            let next = lines.get(i + 1).is_some_and(|n| {
                let nt = n.trim_start();
                described(nt) && !nt.starts_with('-') && n.len() - nt.len() > line.len() - t.len()
            });
            assert!(same || next, "{sub}: no description: {line:?}");
        }
    }
}

#[test]
fn info_json_starts_with_its_format() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = on_mini("info", &["--json"], tmp.path());
    assert_eq!(r.code, 0);
    let first_key = r.stdout.lines().nth(1).unwrap().trim();
    assert!(
        first_key.starts_with("\"format\": \"calvin-tool info"),
        "{first_key}"
    );
}

#[test]
fn info_on_our_parquet_says_it_has_no_npz_files_rather_than_zero() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = on_mini(
        "convert",
        &["--out", "o", "--to", "parquet", "--quiet"],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let r = run(&["info", "o", "--json"], tmp.path());
    assert_eq!(r.code, 0, "{}", r.stderr);
    let doc: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert!(
        doc["splits"][0]["npz_files"].is_null(),
        "{}",
        doc["splits"][0]
    );
    assert_eq!(doc["splits"][0]["frames"], 200);
    let r = run(&["info", "o"], tmp.path());
    let row = r
        .stdout
        .lines()
        .find(|l| l.starts_with("training"))
        .unwrap();
    assert_eq!(row.split_whitespace().nth(3), Some("-"), "{row}");
}
