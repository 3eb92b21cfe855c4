//! The RO / SO / RSO field contract: names, units and source indices, defined once.
//! Parquet columns, the files in `schemas/`, and every later output are generated from here.

use serde::Serialize;

use crate::model::{BlockOrder, COLOURS};

/// How a scene-diff value is scaled (`sdiff_*`), following calvin_env's `to_relative_action`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// metres or joint values: clip +-0.02 then / 0.02
    Position,
    /// radians: wrap to (-pi, pi], clip +-0.05 then / 0.05
    Angle,
    /// 0/1 light states: unscaled
    Binary,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Field {
    pub name: String,
    pub unit: String,
    /// Where the value comes from, e.g. `robot_obs[3]`.
    pub source: String,
    pub kind: Kind,
}

fn f(name: impl Into<String>, unit: &str, source: impl Into<String>, kind: Kind) -> Field {
    Field {
        name: name.into(),
        unit: unit.into(),
        source: source.into(),
        kind,
    }
}

/// RO: `robot_obs`, 15 fields.
pub fn ro() -> Vec<Field> {
    let mut v = Vec::with_capacity(15);
    for (i, a) in ["x", "y", "z"].iter().enumerate() {
        v.push(f(
            format!("tcp_pos_{a}"),
            "m",
            format!("robot_obs[{i}]"),
            Kind::Position,
        ));
    }
    for (i, a) in ["x", "y", "z"].iter().enumerate() {
        v.push(f(
            format!("tcp_euler_{a}"),
            "rad",
            format!("robot_obs[{}]", 3 + i),
            Kind::Angle,
        ));
    }
    v.push(f("gripper_width", "m", "robot_obs[6]", Kind::Position));
    for j in 0..7 {
        v.push(f(
            format!("arm_joint_{j}"),
            "rad",
            format!("robot_obs[{}]", 7 + j),
            Kind::Angle,
        ));
    }
    v.push(f(
        "gripper_action",
        "-1 closed, 1 open",
        "robot_obs[14]",
        Kind::Binary,
    ));
    v
}

const BLOCK: [(&str, &str, Kind); 6] = [
    ("pos_x", "m", Kind::Position),
    ("pos_y", "m", Kind::Position),
    ("pos_z", "m", Kind::Position),
    ("euler_x", "rad", Kind::Angle),
    ("euler_y", "rad", Kind::Angle),
    ("euler_z", "rad", Kind::Angle),
];

/// SO: `scene_obs`, 24 fields; blocks by colour (or by CALVIN's raw slot with `BlockOrder::Raw`).
pub fn so(order: BlockOrder) -> Vec<Field> {
    let mut v = vec![
        f("sliding_door", "m", "scene_obs[0]", Kind::Position),
        f("drawer", "m", "scene_obs[1]", Kind::Position),
        f("button", "m", "scene_obs[2]", Kind::Position),
        // A revolute joint, scaled like the other joints (as calvin-scripts does).
        f("switch", "rad", "scene_obs[3]", Kind::Position),
        f("lightbulb", "0 off, 1 on", "scene_obs[4]", Kind::Binary),
        f("green_light", "0 off, 1 on", "scene_obs[5]", Kind::Binary),
    ];
    for (b, colour) in COLOURS.iter().enumerate() {
        for (k, (suffix, unit, kind)) in BLOCK.iter().enumerate() {
            let (name, source) = match order {
                BlockOrder::Colour => (
                    format!("{colour}_block_{suffix}"),
                    format!("scene_obs[6 + 6*slot({colour}) + {k}]"),
                ),
                BlockOrder::Raw => (
                    format!("slot{b}_block_{suffix}"),
                    format!("scene_obs[{}]", 6 + 6 * b + k),
                ),
            };
            v.push(f(name, unit, source, *kind));
        }
    }
    v
}

const ACTION: [(&str, &str); 7] = [
    ("pos_x", "m"),
    ("pos_y", "m"),
    ("pos_z", "m"),
    ("euler_x", "rad"),
    ("euler_y", "rad"),
    ("euler_z", "rad"),
    ("gripper", "-1 closed, 1 open"),
];

/// `action_*`: absolute target TCP pose (= the next frame's TCP), `actions[i]`.
pub fn action() -> Vec<Field> {
    ACTION
        .iter()
        .enumerate()
        .map(|(i, (n, u))| {
            f(
                format!("action_{n}"),
                u,
                format!("actions[{i}]"),
                Kind::Position,
            )
        })
        .collect()
}

/// `rel_action_*`: CALVIN's scaled, clipped relative action in [-1, 1], `rel_actions[i]`.
pub fn rel_action() -> Vec<Field> {
    ACTION
        .iter()
        .enumerate()
        .map(|(i, (n, _))| {
            f(
                format!("rel_action_{n}"),
                "scaled, [-1, 1]",
                format!("rel_actions[{i}]"),
                Kind::Position,
            )
        })
        .collect()
}

/// Scene-difference convention.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DiffDirection {
    /// `scene_t - scene_{t-1}`, 0 at each episode's first frame
    Backward,
    /// `scene_{t+1} - scene_t`, 0 at each episode's last frame
    Forward,
}

/// `diff_*` (raw, SO units) and `sdiff_*` (scaled) fields, named after the SO fields.
/// The forward convention is named as such: `fdiff_*`, `fsdiff_*`.
pub fn diff(order: BlockOrder, dir: DiffDirection, scaled: bool) -> Vec<Field> {
    let prefix = match (dir, scaled) {
        (DiffDirection::Backward, false) => "diff_",
        (DiffDirection::Backward, true) => "sdiff_",
        (DiffDirection::Forward, false) => "fdiff_",
        (DiffDirection::Forward, true) => "fsdiff_",
    };
    so(order)
        .into_iter()
        .map(|s| {
            let unit = if !scaled {
                s.unit.clone()
            } else {
                match s.kind {
                    Kind::Position => "scaled: clip +-0.02 then /0.02".to_string(),
                    Kind::Angle => "scaled: clip +-0.05 rad then /0.05".to_string(),
                    Kind::Binary => s.unit.clone(),
                }
            };
            let source = match dir {
                DiffDirection::Backward => format!("{name}[t] - {name}[t-1]", name = s.name),
                DiffDirection::Forward => format!("{name}[t+1] - {name}[t]", name = s.name),
            };
            Field {
                name: format!("{prefix}{}", s.name),
                unit,
                source,
                kind: s.kind,
            }
        })
        .collect()
}

/// Which observation columns an output keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ObsSchema {
    /// robot observation only (15)
    Ro,
    /// scene observation only (24), with scene diffs
    So,
    /// both (39), with scene diffs
    Rso,
}

impl ObsSchema {
    pub fn has_ro(self) -> bool {
        self != ObsSchema::So
    }
    pub fn has_so(self) -> bool {
        self != ObsSchema::Ro
    }
    pub fn name(self) -> &'static str {
        match self {
            ObsSchema::Ro => "ro",
            ObsSchema::So => "so",
            ObsSchema::Rso => "rso",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_counts_and_names_follow_the_contract() {
        assert_eq!(ro().len(), 15);
        assert_eq!(so(BlockOrder::Colour).len(), 24);
        assert_eq!(ro()[14].name, "gripper_action");
        assert_eq!(so(BlockOrder::Colour)[6].name, "red_block_pos_x");
        assert_eq!(so(BlockOrder::Colour)[23].name, "pink_block_euler_z");
        assert_eq!(so(BlockOrder::Raw)[12].name, "slot1_block_pos_x");
        assert_eq!(
            diff(BlockOrder::Colour, DiffDirection::Backward, true)[9].name,
            "sdiff_red_block_euler_x"
        );
        assert_eq!(rel_action()[6].name, "rel_action_gripper");
    }
}
