//! The one frame model every source yields and every sink and derivation consumes.
//! Nothing here knows about npz, MCAP or Parquet.

use serde::Serialize;

/// CALVIN's 34 tasks; the index is CALVIN's task id (enumeration order of
/// `new_playtable_tasks.yaml`, as `Tasks.task_to_id` builds it).
pub const TASKS: [&str; 34] = [
    "rotate_red_block_right",
    "rotate_red_block_left",
    "rotate_blue_block_right",
    "rotate_blue_block_left",
    "rotate_pink_block_right",
    "rotate_pink_block_left",
    "push_red_block_right",
    "push_red_block_left",
    "push_blue_block_right",
    "push_blue_block_left",
    "push_pink_block_right",
    "push_pink_block_left",
    "move_slider_left",
    "move_slider_right",
    "open_drawer",
    "close_drawer",
    "lift_red_block_table",
    "lift_red_block_slider",
    "lift_red_block_drawer",
    "lift_blue_block_table",
    "lift_blue_block_slider",
    "lift_blue_block_drawer",
    "lift_pink_block_table",
    "lift_pink_block_slider",
    "lift_pink_block_drawer",
    "place_in_slider",
    "place_in_drawer",
    "stack_block",
    "unstack_block",
    "turn_on_lightbulb",
    "turn_off_lightbulb",
    "turn_on_led",
    "turn_off_led",
    "push_into_drawer",
];

pub fn task_id(name: &str) -> Option<usize> {
    TASKS.iter().position(|t| *t == name)
}

/// Block colours in SO order.
pub const COLOURS: [&str; 3] = ["red", "blue", "pink"];

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum Scene {
    A,
    B,
    C,
    D,
}

impl Scene {
    pub const ALL: [Scene; 4] = [Scene::A, Scene::B, Scene::C, Scene::D];

    pub fn from_calvin(name: &str) -> Option<Scene> {
        match name.strip_prefix("calvin_scene_").unwrap_or(name) {
            "A" => Some(Scene::A),
            "B" => Some(Scene::B),
            "C" => Some(Scene::C),
            "D" => Some(Scene::D),
            _ => None,
        }
    }
    pub fn letter(self) -> &'static str {
        match self {
            Scene::A => "A",
            Scene::B => "B",
            Scene::C => "C",
            Scene::D => "D",
        }
    }
    /// Colour (index into [`COLOURS`]) of each `scene_obs` block slot: the order of the scene
    /// YAML's `movable_objects` (calvin_env `conf/scene/calvin_scene_X.yaml`).
    pub fn slot_colours(self) -> [usize; 3] {
        match self {
            Scene::A => [2, 1, 0], // pink, blue, red
            Scene::B => [0, 1, 2], // red, blue, pink
            Scene::C => [1, 0, 2], // blue, red, pink
            Scene::D => [0, 1, 2], // red, blue, pink
        }
    }
}

/// How `scene_obs` block slots are laid out in outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BlockOrder {
    /// red, blue, pink in every scene (slots reordered by the frame's scene)
    Colour,
    /// CALVIN's stored slot order, which differs per scene; fields named `slotN_block_*`
    Raw,
}

/// One 30 Hz step: the four state vectors, always f64 (f32 sources widen exactly).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// CALVIN's global frame id (the number in `episode_XXXXXXX.npz`).
    pub frame: u64,
    pub robot_obs: [f64; 15],
    /// As stored: block slots in the scene's own order. Use [`Frame::so`] for SO.
    pub scene_obs: [f64; 24],
    pub actions: [f64; 7],
    pub rel_actions: [f64; 7],
}

impl Frame {
    /// The SO vector for `scene` in the requested block order.
    pub fn so(&self, scene: Scene, order: BlockOrder) -> [f64; 24] {
        let mut out = self.scene_obs;
        if order == BlockOrder::Colour {
            for (slot, &colour) in scene.slot_colours().iter().enumerate() {
                out[6 + 6 * colour..12 + 6 * colour]
                    .copy_from_slice(&self.scene_obs[6 + 6 * slot..12 + 6 * slot]);
            }
        }
        out
    }
}

/// CALVIN's stored `scene_obs` (scene-dependent slots) from an SO vector in `order`.
pub fn raw_scene_obs(so: &[f64; 24], scene: Scene, order: BlockOrder) -> [f64; 24] {
    let mut raw = *so;
    if order == BlockOrder::Colour {
        for (slot, &c) in scene.slot_colours().iter().enumerate() {
            raw[6 + 6 * slot..12 + 6 * slot].copy_from_slice(&so[6 + 6 * c..12 + 6 * c]);
        }
    }
    raw
}

/// One CALVIN recording ("episode" in `ep_start_end_ids.npy`), both ends inclusive.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Episode {
    pub split: String,
    /// Index within its split, 0-based, ordered by start frame.
    pub index: usize,
    pub scene: Scene,
    pub start: u64,
    pub end: u64,
}

impl Episode {
    /// Frames in the episode (never 0: both ends are inclusive).
    #[allow(clippy::len_without_is_empty)]
    pub fn len(&self) -> u64 {
        self.end - self.start + 1
    }
    pub fn contains(&self, frame: u64) -> bool {
        self.start <= frame && frame <= self.end
    }
}

/// One language annotation: CALVIN's raw `(start, end)` means frames `[start, end)`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Annotation {
    pub split: String,
    pub lang_folder: String,
    /// Position in `auto_lang_ann.npy`.
    pub index: usize,
    pub task: String,
    pub task_id: Option<usize>,
    pub instruction: String,
    pub start: u64,
    pub end: u64,
    /// Episode index holding `[start, end)`, when one does.
    pub episode: Option<usize>,
    #[serde(skip)]
    pub embedding: Option<Vec<f32>>,
}

/// The conventions every output follows, as manifests and MCAP metadata state them
/// (docs/conventions.md explains each).
pub fn conventions() -> serde_json::Value {
    serde_json::json!({
        "episode_ranges": "ep_start_end_ids.npy rows are inclusive [first, last]; episodes sorted by first frame",
        "annotation_ranges": "auto_lang_ann indx (start, end) means frames [start, end); last_frame = end - 1",
        "timestamp": "nominal 30 Hz: frame / 30 s (CALVIN stores no clock)",
        "scene_diff": "backward (default): diff_t = so_t - so_{t-1} within an episode, 0 at its first frame; forward (--scene-diff forward, fdiff_*/fsdiff_*): so_{t+1} - so_t, 0 at its last frame; angles wrapped to (-pi, pi]; sdiff scales positions/joints clip +-0.02 /0.02, angles clip +-0.05 /0.05, lights unscaled",
        "block_order": "SO names blocks by colour; CALVIN's slots (A: pink, blue, red; B, D: red, blue, pink; C: blue, red, pink) are reordered by the frame's scene",
        "actions": "action_* = absolute target TCP pose = next frame's TCP state; rel_action_* = CALVIN's clipped, scaled relative action",
        "dtype": "state vectors float64 (float32 sources widen exactly); embeddings float32",
    })
}

/// Part of one episode a run (or a shard of it) handles: frames `first..=last`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Piece {
    /// Index into the run's splits.
    pub split: usize,
    pub episode: usize,
    pub first: u64,
    pub last: u64,
}

/// Which shard of a sharded run this is (`--num-shards`, a Slurm array task): shard `index` of
/// `count`. A pair of numbers every layer passes on; `pipeline::shard` plans the cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}
