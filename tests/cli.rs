//! The binary end to end on the fixtures: info, validate, convert, schema.

mod common;
use common::*;

use std::fs::File;

use arrow::array::{Array, Float64Array, Int64Array, StringArray};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

#[test]
fn every_subcommand_has_help() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    for sub in [
        "info", "validate", "convert", "dump", "windows", "stats", "split", "schema",
    ] {
        let r = run(&[sub, "--help"], tmp.path());
        assert_eq!(r.code, 0, "{sub}");
        assert!(
            r.stdout.contains("Usage: calvin-tool"),
            "{sub}: {}",
            r.stdout
        );
    }
}

#[test]
fn validate_is_clean_on_the_fixtures() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    for ds in ["mini_D", "mini_ABC"] {
        let r = run(&["validate", fixture(ds).to_str().unwrap()], tmp.path());
        assert_eq!(r.code, 0, "{ds}: {}{}", r.stdout, r.stderr);
        assert!(r.stdout.is_empty(), "{}", r.stdout);
    }
}

#[test]
fn info_reports_layout_facts() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = run(
        &["info", "--json", fixture("mini_D").to_str().unwrap()],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let doc: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let t = &doc["splits"][0];
    assert_eq!(t["name"], "training");
    assert_eq!(
        t["episode_rows"],
        serde_json::json!([[260, 339], [70, 149], [150, 189]])
    );
    assert_eq!(t["stray_frames"], serde_json::json!([69]));
    assert_eq!(t["gaps"], serde_json::json!([[190, 259]]));
    assert_eq!(t["lang_folders"][1]["name"], "lang_clip_ViTB32");
    assert_eq!(t["lang_folders"][1]["embedding_dim"], 512);
    let human = run(&["info", fixture("mini_D").to_str().unwrap()], tmp.path());
    assert!(
        human
            .stdout
            .contains("stray files (outside every episode, ignored): episode_0000069.npz"),
        "{}",
        human.stdout
    );
}

fn read_parquet(path: &std::path::Path) -> Vec<arrow::array::RecordBatch> {
    read_parquet_with_schema(path).1
}

fn read_parquet_with_schema(
    path: &std::path::Path,
) -> (arrow::datatypes::SchemaRef, Vec<arrow::array::RecordBatch>) {
    let f = File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let b = ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
    let schema = b.schema().clone();
    (schema, b.build().unwrap().map(|b| b.unwrap()).collect())
}

fn col<'a, T: 'static>(b: &'a arrow::array::RecordBatch, name: &str) -> &'a T {
    b.column_by_name(name)
        .unwrap_or_else(|| panic!("no column {name}"))
        .as_any()
        .downcast_ref::<T>()
        .unwrap()
}

#[test]
fn convert_writes_ordered_frames_with_the_schema_of_schemas_dir() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let out = tmp.path().join("out");
    let r = run(
        &[
            "convert",
            fixture("mini_D").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--row-group-rows",
            "64",
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let listed = files(&out);
    assert_eq!(
        listed,
        [
            "manifest.json",
            "mcap/training/episode_0000070_0000149.mcap",
            "mcap/training/episode_0000150_0000189.mcap",
            "mcap/training/episode_0000260_0000339.mcap",
            "mcap/validation/episode_0000000_0000069.mcap",
            "mcap/validation/episode_0000190_0000259.mcap",
            "parquet/annotations.parquet",
            "parquet/episodes.parquet",
            "parquet/frames/split=training/part-00000.parquet",
            "parquet/frames/split=validation/part-00000.parquet",
            "parquet/task_embeddings.parquet"
        ]
    );
    let (md, batches) =
        read_parquet_with_schema(&out.join("parquet/frames/split=training/part-00000.parquet"));
    // column names and order: exactly the checked-in schema file
    let schema_file: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("schemas/parquet/frames_rso.json")).unwrap(),
    )
    .unwrap();
    let want: Vec<&str> = schema_file["fields"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    let got: Vec<String> = batches[0]
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    assert_eq!(got, want);
    let frames: Vec<i64> = batches
        .iter()
        .flat_map(|b| col::<Int64Array>(b, "frame").values().to_vec())
        .collect();
    let expect: Vec<i64> = (70..=189).chain(260..=339).collect();
    assert_eq!(
        frames, expect,
        "rows in (episode, frame) order; the stray frame 69 is not there"
    );
    // backward diffs: 0 at each episode's first frame, so_t - so_{t-1} after, yaw wrapped
    let mut prev: Option<(i64, f64)> = None;
    for b in &batches {
        let ep = col::<Int64Array>(b, "episode");
        let yaw = col::<Float64Array>(b, "red_block_euler_z");
        let dyaw = col::<Float64Array>(b, "diff_red_block_euler_z");
        let sdyaw = col::<Float64Array>(b, "sdiff_red_block_euler_z");
        for i in 0..b.num_rows() {
            match prev {
                Some((e, y)) if e == ep.value(i) => {
                    let d = yaw.value(i) - y;
                    let w = (d + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                        - std::f64::consts::PI;
                    assert_eq!(dyaw.value(i), w);
                    assert!(
                        dyaw.value(i).abs() < 0.1,
                        "wrapped yaw diff {}",
                        dyaw.value(i)
                    );
                    assert_eq!(sdyaw.value(i), w.clamp(-0.05, 0.05) / 0.05);
                }
                _ => assert_eq!((dyaw.value(i), sdyaw.value(i)), (0.0, 0.0)),
            }
            prev = Some((ep.value(i), yaw.value(i)));
        }
    }
    let raw_jump = batches.iter().any(|b| {
        let y = col::<Float64Array>(b, "red_block_euler_z");
        (1..b.num_rows()).any(|i| (y.value(i) - y.value(i - 1)).abs() > 6.0)
    });
    assert!(raw_jump, "the fixture's red block yaw crosses +-pi");
    assert_eq!(md.metadata()["calvin_tool.schema"], "rso");
    assert_eq!(
        md.field_with_name("tcp_euler_x").unwrap().metadata()["source"],
        "robot_obs[3]"
    );
    assert_eq!(
        md.field_with_name("tcp_euler_x").unwrap().metadata()["unit"],
        "rad"
    );

    let eps = read_parquet(&out.join("parquet/episodes.parquet"));
    assert_eq!(
        col::<Int64Array>(&eps[0], "first_frame").values().to_vec(),
        vec![70, 150, 260, 0, 190]
    );
    assert_eq!(col::<StringArray>(&eps[0], "split").value(3), "validation");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["counts"]["training"]["frames"], 200);
    assert_eq!(manifest["files"].as_array().unwrap().len(), 10);
}

#[test]
fn narrower_schemas_drop_observation_columns() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    for (schema, has, lacks) in [
        ("ro", "tcp_pos_x", "drawer"),
        ("so", "diff_drawer", "tcp_pos_x"),
    ] {
        let out = tmp.path().join(schema);
        let r = run(
            &[
                "convert",
                fixture("mini_ABC").to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--schema",
                schema,
            ],
            tmp.path(),
        );
        assert_eq!(r.code, 0, "{}", r.stderr);
        let b = read_parquet(&out.join("parquet/frames/split=training/part-00000.parquet"));
        let s = b[0].schema();
        assert!(
            s.field_with_name(has).is_ok() && s.field_with_name(lacks).is_err(),
            "{schema}"
        );
        assert!(s.field_with_name("rel_action_gripper").is_ok());
    }
}

#[test]
fn existing_output_is_refused_unless_forced() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let out = tmp.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let ds = fixture("mini_ABC");
    let r = run(
        &[
            "convert",
            ds.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        tmp.path(),
    );
    // A folder with a user's own file is fine; a second convert into it needs --force.
    assert_eq!(r.code, 0, "{}", r.stderr);
    let r = run(
        &[
            "convert",
            ds.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 2);
    assert!(
        r.stderr
            .contains("manifest.json: exists: OUT holds output of an earlier run"),
        "{}",
        r.stderr
    );
    let r = run(
        &[
            "convert",
            ds.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--force",
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        out.join("notes.txt").exists(),
        "--force replaces only calvin-tool's outputs"
    );
    assert!(out.join("manifest.json").exists());
}

#[test]
fn schema_files_match_the_code() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let r = run(
        &[
            "schema",
            "--check",
            repo().join("schemas").to_str().unwrap(),
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    // and the check can fail: a stale copy is reported
    let stale = tmp.path().join("schemas");
    run(&["schema", "--out", stale.to_str().unwrap()], tmp.path());
    std::fs::write(stale.join("fields.json"), "{}").unwrap();
    let r = run(&["schema", "--check", stale.to_str().unwrap()], tmp.path());
    assert_eq!(r.code, 1);
    assert!(
        r.stdout.contains("fields.json: differs from the code"),
        "{}",
        r.stdout
    );
}

#[test]
fn validate_reads_our_outputs_back() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let out = tmp.path().join("out");
    let r = run(
        &[
            "convert",
            fixture("mini_ABC").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--images",
            "none",
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    for src in [out.clone(), out.join("mcap")] {
        let r = run(&["validate", src.to_str().unwrap()], tmp.path());
        assert_eq!(r.code, 0, "{}: {}{}", src.display(), r.stdout, r.stderr);
        assert!(r.stderr.contains("ok: 200 frames"), "{}", r.stderr);
    }
    let part = out.join("parquet/frames/split=training/part-00000.parquet");
    let bytes = std::fs::read(&part).unwrap();
    std::fs::write(&part, &bytes[..bytes.len() / 2]).unwrap();
    let r = run(&["validate", out.to_str().unwrap()], tmp.path());
    assert_ne!(r.code, 0);
    assert!(
        format!("{}{}", r.stdout, r.stderr).contains("part-00000.parquet"),
        "{}{}",
        r.stdout,
        r.stderr
    );
}
