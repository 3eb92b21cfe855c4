//! The dataset's features: names, dtypes, shapes, the data file's Arrow schema, a frame's values.

use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};

use crate::model::{BlockOrder, Frame};
use crate::schema;
use crate::source::calvin::npz::{self, Key};

use super::*;

/// The video features: the two RGB cameras, then (`--depth`) the two depth cameras.
pub const VIDEOS: [(&str, Key); 4] = [
    ("observation.images.static", npz::RGB_STATIC),
    ("observation.images.gripper", npz::RGB_GRIPPER),
    ("observation.images.depth_static", npz::DEPTH_STATIC),
    ("observation.images.depth_gripper", npz::DEPTH_GRIPPER),
];

/// The RGB cameras (what tests and callers without depth name).
pub const CAMERAS: [(&str, Key); 2] = [VIDEOS[0], VIDEOS[1]];

/// The video features of a dataset with or without depth.
pub fn cameras(depth: bool) -> &'static [(&'static str, Key)] {
    &VIDEOS[..if depth { 4 } else { 2 }]
}

/// Whether video feature `i` (into [`VIDEOS`]) is a depth camera.
pub fn is_depth(i: usize) -> bool {
    i >= 2
}

/// What a feature holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Kind {
    /// float32 vector of this width
    Vector(usize),
    /// int64 or float32 scalar
    Int,
    Float,
    /// video feature index into [`VIDEOS`]
    Video(usize),
}

pub(super) struct Feature {
    pub(super) name: &'static str,
    pub(super) kind: Kind,
    pub(super) names: Option<Vec<String>>,
}

/// Every feature of the dataset in info.json's order: the one list the data columns, the stats
/// and info.json are made from.
pub(super) fn features(o: &Options) -> Vec<Feature> {
    features_of(o.action, o.video.is_some(), o.depth)
}

pub(super) fn features_of(action: Action, video: bool, depth: bool) -> Vec<Feature> {
    let names = |v: Vec<schema::Field>| Some(v.into_iter().map(|f| f.name).collect());
    let action = match action {
        Action::Relative => schema::rel_action(),
        Action::Absolute => schema::action(),
    };
    let mut v = vec![
        Feature {
            name: "observation.state",
            kind: Kind::Vector(15),
            names: names(schema::ro()),
        },
        Feature {
            name: "observation.environment_state",
            kind: Kind::Vector(24),
            names: names(schema::so(BlockOrder::Colour)),
        },
        Feature {
            name: "action",
            kind: Kind::Vector(7),
            names: names(action),
        },
    ];
    if video {
        for (i, (name, _)) in cameras(depth).iter().enumerate() {
            v.push(Feature {
                name,
                kind: Kind::Video(i),
                names: Some(["height", "width", "channels"].map(String::from).to_vec()),
            });
        }
    }
    v.push(Feature {
        name: "timestamp",
        kind: Kind::Float,
        names: None,
    });
    for name in [
        "frame_index",
        "episode_index",
        "index",
        "task_index",
        "calvin_frame",
    ] {
        v.push(Feature {
            name,
            kind: Kind::Int,
            names: None,
        });
    }
    v
}

pub(super) fn item(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

pub(super) fn data_schema(feats: &[Feature]) -> SchemaRef {
    let fields: Vec<Field> = feats
        .iter()
        .filter_map(|f| match f.kind {
            Kind::Vector(n) => Some(Field::new(
                f.name,
                DataType::FixedSizeList(item(DataType::Float32), n as i32),
                true,
            )),
            Kind::Float => Some(Field::new(f.name, DataType::Float32, true)),
            Kind::Int => Some(Field::new(f.name, DataType::Int64, true)),
            Kind::Video(_) => None,
        })
        .collect();
    Arc::new(Schema::new(fields))
}

/// A frame's values of the non-video features, in feature order (floats as stored: f32).
pub(super) fn frame_values(o: &Options, fr: &Frame, scene: crate::model::Scene) -> [Vec<f32>; 3] {
    let state = fr.robot_obs.map(|x| x as f32).to_vec();
    let env = fr.so(scene, BlockOrder::Colour).map(|x| x as f32).to_vec();
    let act = match o.action {
        Action::Relative => fr.rel_actions,
        Action::Absolute => fr.actions,
    }
    .map(|x| x as f32)
    .to_vec();
    [state, env, act]
}

/// Columns (one per dimension) of a feature's values; videos have none.
pub(super) fn width(f: &Feature) -> usize {
    match f.kind {
        Kind::Vector(n) => n,
        Kind::Int | Kind::Float => 1,
        Kind::Video(_) => 0,
    }
}
