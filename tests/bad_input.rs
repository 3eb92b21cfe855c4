//! Bad input: each case gives a clear error naming the file and the problem, a non-zero exit,
//! no panic, memory bounded by the real file size, and no half-written output.

mod common;
use common::*;

/// (case folder in fixtures/bad, file the message must name, what it must say)
const CASES: &[(&str, &str, &str)] = &[
    ("truncated_npz", "episode_0000001.npz", "not a readable npz"),
    (
        "corrupt_npz",
        "episode_0000001.npz",
        "robot_obs.npy: corrupt data",
    ),
    (
        "missing_member",
        "episode_0000001.npz",
        "missing member scene_obs.npy",
    ),
    (
        "wrong_dtype",
        "episode_0000001.npz",
        "robot_obs.npy: dtype '<i8', expected '<f8' or '<f4'",
    ),
    (
        "wrong_shape",
        "episode_0000001.npz",
        "robot_obs.npy: shape (14,), expected (15,)",
    ),
    (
        "lying_header",
        "episode_0000001.npz",
        "robot_obs.npy: shape (1000000000000,), expected (15,)",
    ),
    ("missing_frame", "episode_0000001.npz", "missing frame file"),
    (
        "annotation_outside_episode",
        "auto_lang_ann.npy",
        "covers frames [1, 10), which do not lie inside one episode",
    ),
    (
        "scene_not_covered",
        "scene_info.npy",
        "no scene covers episode [0, 2]",
    ),
    (
        "truncated_side_file",
        "ep_start_end_ids.npy",
        "npy data truncated",
    ),
    (
        "pickle_deep_nesting",
        "auto_lang_ann.npy",
        "pickle nests deeper than 64 levels",
    ),
    (
        "pickle_huge_length",
        "auto_lang_ann.npy",
        "pickle truncated: needs 4611686018427387904 bytes",
    ),
    (
        "pickle_unknown_opcode",
        "auto_lang_ann.npy",
        "unsupported pickle opcode 0xff",
    ),
    (
        "pickle_memo_bomb",
        "auto_lang_ann.npy",
        "pickle expands beyond its own size",
    ),
];

const MEM_KIB: u64 = 1 << 20; // 1 GiB of address space: far below what any lying size claims

#[test]
fn validate_reports_each_problem_with_its_file() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    for (case, file, what) in CASES {
        let ds = fixture("bad").join(case);
        let r = run_capped(
            &["validate", "--quiet", ds.to_str().unwrap()],
            tmp.path(),
            MEM_KIB,
        );
        let all = format!("{}{}", r.stdout, r.stderr);
        assert!(r.code == 1 || r.code == 2, "{case}: exit {}\n{all}", r.code);
        let line = all
            .lines()
            .find(|l| l.contains(what))
            .unwrap_or_else(|| panic!("{case}: no {what:?} in\n{all}"));
        assert!(
            line.contains(&format!("{case}/training/")) && line.contains(file),
            "{case}: {line}"
        );
        assert!(!all.contains("panicked"), "{case}: {all}");
    }
}

#[test]
fn convert_fails_cleanly_and_leaves_no_finished_file() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    for (case, file, what) in CASES {
        let ds = fixture("bad").join(case);
        let out = tmp.path().join(case);
        let r = run_capped(
            &[
                "convert",
                ds.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            tmp.path(),
            MEM_KIB,
        );
        assert_eq!(r.code, 2, "{case}: {}", r.stderr);
        assert!(
            r.stderr.starts_with("error: ") && r.stderr.contains(file) && r.stderr.contains(what),
            "{case}: {}",
            r.stderr
        );
        assert!(!r.stderr.contains("panicked"), "{case}: {}", r.stderr);
        let left = files(&out);
        assert!(
            left.iter()
                .all(|f| !f.ends_with(".parquet") && !f.ends_with("manifest.json")),
            "{case} left files that look finished: {left:?}"
        );
    }
}

#[test]
fn missing_dataset_and_empty_folder_are_clear_errors() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = run(&["info", "no/such/dir"], tmp.path());
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("no/such/dir: does not exist"),
        "{}",
        r.stderr
    );
    let r = run(&["info", "."], tmp.path());
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("no CALVIN split here"), "{}", r.stderr);
}
