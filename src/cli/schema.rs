//! `calvin-tool schema --out schemas/ | --check schemas/`
//!
//! Writes (or checks) the files in `schemas/` from the code's single definition of the fields
//! (`src/schema.rs`) and tables (`src/sink/parquet.rs`). The test suite runs `--check`, so the
//! checked-in files cannot drift from what the tool writes.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use arrow::datatypes::Schema;
use serde_json::{json, Value};

use crate::error::{Error, IoContext, Result};
use crate::model::BlockOrder;
use crate::msg::topics;
use crate::schema::{self, DiffDirection, ObsSchema};
use crate::sink::parquet as pq;

/// Write or check the generated schema files.
#[derive(clap::Args)]
pub struct Args {
    /// Write the schema files into this folder
    #[arg(long, conflicts_with = "check")]
    pub out: Option<PathBuf>,
    /// Compare this folder's schema files with what the code defines; exit 1 on a difference
    #[arg(long)]
    pub check: Option<PathBuf>,
}

fn fields_json(v: &[schema::Field]) -> Value {
    json!(v
        .iter()
        .map(|f| json!({"name": f.name, "unit": f.unit, "source": f.source}))
        .collect::<Vec<_>>())
}

pub fn arrow_json(s: &Schema) -> Value {
    let mut meta: Vec<_> = s.metadata().iter().collect();
    meta.sort();
    json!({
        "fields": s.fields().iter().map(|f| {
            let mut m: Vec<_> = f.metadata().iter().collect();
            m.sort();
            json!({"name": f.name(), "type": f.data_type().to_string(), "nullable": f.is_nullable(),
                   "metadata": m.into_iter().collect::<std::collections::BTreeMap<_, _>>()})
        }).collect::<Vec<_>>(),
        "metadata": meta.into_iter().collect::<std::collections::BTreeMap<_, _>>(),
    })
}

/// Every generated file: (relative path, contents).
pub fn files() -> Vec<(String, String)> {
    let c = BlockOrder::Colour;
    let fields = json!({
        "ro": fields_json(&schema::ro()),
        "so": fields_json(&schema::so(c)),
        "so_raw_slots": fields_json(&schema::so(BlockOrder::Raw)),
        "rso": fields_json(&[schema::ro(), schema::so(c)].concat()),
        "action": fields_json(&schema::action()),
        "rel_action": fields_json(&schema::rel_action()),
        "scene_diff_raw": fields_json(&schema::diff(c, DiffDirection::Backward, false)),
        "scene_diff": fields_json(&schema::diff(c, DiffDirection::Backward, true)),
    });
    let mut out = vec![("fields.json".to_string(), fields)];
    for obs in [ObsSchema::Ro, ObsSchema::So, ObsSchema::Rso] {
        out.push((
            format!("parquet/frames_{}.json", obs.name()),
            arrow_json(&pq::frames_schema(pq::FrameLayout {
                obs,
                order: c,
                diff: DiffDirection::Backward,
            })),
        ));
    }
    out.push((
        "parquet/episodes.json".into(),
        arrow_json(&pq::episodes_schema()),
    ));
    // D depends on the language model; 384 is CALVIN's default (paraphrase-MiniLM-L6-v2).
    out.push((
        "parquet/annotations.json".into(),
        arrow_json(&pq::annotations_schema(Some(384))),
    ));
    out.push((
        "parquet/task_embeddings.json".into(),
        arrow_json(&pq::task_embeddings_schema(384)),
    ));
    // MCAP: the vector topics' field names (JointState name[]) and our message definitions.
    let names = |v: Vec<schema::Field>| v.into_iter().map(|f| f.name).collect::<Vec<_>>();
    let vector = |topic: &str, fields: Vec<schema::Field>| json!({"topic": topic, "schema": topics::JOINT_STATE, "encoding": "cdr", "name": names(fields)});
    out.push((
        "mcap/topics.json".into(),
        json!({
            "vectors": [
                vector(topics::ROBOT_OBS, schema::ro()),
                vector(topics::SCENE_OBS, schema::so(c)),
                vector(topics::ACTIONS, schema::action()),
                vector(topics::REL_ACTIONS, schema::rel_action()),
            ],
            "annotation": {"topic": topics::ANNOTATION, "schema": topics::ANNOTATION_TYPE, "encoding": "cdr"},
            "foxglove": {"/tf": "foxglove.FrameTransforms", "/language": "foxglove.Log",
                         "/scene/red_block": "foxglove.VoxelGrid", "/scene/blue_block": "foxglove.VoxelGrid",
                         "/scene/pink_block": "foxglove.VoxelGrid", "/scene/tcp": "foxglove.PointCloud",
                         "/scene/tcp_path": "foxglove.PointCloud",
                         "/static_camera/calibration": "foxglove.CameraCalibration",
                         "/gripper_camera/calibration": "foxglove.CameraCalibration",
                         "/rgb_static": "foxglove.RawImage", "/rgb_gripper": "foxglove.RawImage"},
            "depth": {"topics": ["/depth_static", "/depth_gripper"], "schema": topics::IMAGE, "encoding": "cdr", "image_encoding": "32FC1"},
            "metadata": [topics::META_RECORDING, topics::META_ANNOTATIONS],
            "attachments": [topics::ATT_STATISTICS, topics::ATT_TASK_EMBEDDINGS],
        }),
    ));
    let mut text: Vec<(String, String)> = out
        .into_iter()
        .map(|(p, v)| (p, serde_json::to_string_pretty(&v).expect("json") + "\n"))
        .collect();
    text.push((
        "mcap/sensor_msgs_JointState.msg".into(),
        topics::joint_state_schema(),
    ));
    text.push((
        "mcap/calvin_msgs_Annotation.msg".into(),
        topics::annotation_schema(),
    ));
    text.push(("mcap/sensor_msgs_Image.msg".into(), topics::image_schema()));
    text
}

pub fn run(a: Args) -> Result<ExitCode> {
    match (a.out, a.check) {
        (Some(dir), None) => {
            for (rel, text) in files() {
                let p = dir.join(&rel);
                std::fs::create_dir_all(p.parent().unwrap()).at(&p)?;
                std::fs::write(&p, text).at(&p)?;
            }
            Ok(ExitCode::SUCCESS)
        }
        (None, Some(dir)) => {
            let stale: Vec<String> = files()
                .into_iter()
                .filter(|(rel, text)| {
                    std::fs::read_to_string(Path::new(&dir).join(rel))
                        .ok()
                        .as_deref()
                        != Some(text)
                })
                .map(|(rel, _)| rel)
                .collect();
            if stale.is_empty() {
                crate::note!("schemas up to date");
                Ok(ExitCode::SUCCESS)
            } else {
                for s in &stale {
                    say!(
                        "{}: differs from the code (regenerate: calvin-tool schema --out {})",
                        dir.join(s).display(),
                        dir.display()
                    )?;
                }
                Ok(ExitCode::from(1))
            }
        }
        _ => Err(Error::msg("give --out DIR or --check DIR")),
    }
}
