//! Per-frame feature rows of one episode: RO, SO, actions, relative actions and the scene diffs,
//! and the named feature groups that windows select from (docs/spec/schemas.md).

use crate::derive::scene_diff;
use crate::error::{Error, Result};
use crate::model::{BlockOrder, Frame, Scene};
use crate::schema::{self, DiffDirection, Field};

/// Every numeric column, in order: RO (15), SO (24), action (7), rel_action (7), diff (24),
/// scaled diff (24). The diff names carry the direction (`diff_`/`sdiff_` or `fdiff_`/`fsdiff_`).
pub fn all_fields(order: BlockOrder, dir: DiffDirection) -> Vec<Field> {
    [
        schema::ro(),
        schema::so(order),
        schema::action(),
        schema::rel_action(),
        schema::diff(order, dir, false),
        schema::diff(order, dir, true),
    ]
    .concat()
}

pub const WIDTH: usize = 15 + 24 + 7 + 7 + 24 + 24;

/// The groups windows can ask for, in the order `--features` lists them.
pub const GROUPS: [&str; 11] = [
    "ro",
    "so",
    "rso",
    "tcp",
    "joints",
    "gripper",
    "action",
    "rel_action",
    "rel_action6",
    "scene_diff",
    "scene_diff_raw",
];

/// The thesis's action-classification input: tcp + rel_action6 + scene_diff = 36 features.
pub const DEFAULT_GROUPS: [&str; 3] = ["tcp", "rel_action6", "scene_diff"];

/// Column indices (into [`all_fields`]) of a group.
pub fn group(name: &str) -> Result<Vec<usize>> {
    let r = |a: usize, b: usize| (a..b).collect::<Vec<_>>();
    let (so, act, rel, diff, sdiff) = (15, 39, 46, 53, 77);
    Ok(match name {
        "ro" => r(0, 15),
        "so" => r(so, so + 24),
        "rso" => r(0, 39),
        "tcp" => r(0, 6),
        "joints" => r(7, 14),
        "gripper" => vec![6, 14],
        "action" => r(act, act + 7),
        "rel_action" => r(rel, rel + 7),
        "rel_action6" => r(rel, rel + 6),
        "scene_diff" => r(sdiff, sdiff + 24),
        "scene_diff_raw" => r(diff, diff + 24),
        _ => {
            return Err(Error::msg(format!(
                "unknown feature group {name:?}; groups: {}",
                GROUPS.join(", ")
            )))
        }
    })
}

/// All [`WIDTH`] values of every frame of one episode (frames in order, one scene).
pub fn episode_rows(
    frames: &[Frame],
    scene: Scene,
    order: BlockOrder,
    dir: DiffDirection,
) -> Vec<[f64; WIDTH]> {
    let kinds: Vec<schema::Kind> = schema::so(order).iter().map(|f| f.kind).collect();
    let so: Vec<[f64; 24]> = frames.iter().map(|f| f.so(scene, order)).collect();
    let n = frames.len();
    (0..n)
        .map(|t| {
            let mut row = [0.0; WIDTH];
            let f = &frames[t];
            row[..15].copy_from_slice(&f.robot_obs);
            row[15..39].copy_from_slice(&so[t]);
            row[39..46].copy_from_slice(&f.actions);
            row[46..53].copy_from_slice(&f.rel_actions);
            // backward: so_t - so_{t-1} (0 at the first frame); forward: so_{t+1} - so_t (0 at the last)
            let pair = match dir {
                DiffDirection::Backward => (t > 0).then(|| (&so[t - 1], &so[t])),
                DiffDirection::Forward => (t + 1 < n).then(|| (&so[t], &so[t + 1])),
            };
            if let Some((a, b)) = pair {
                for i in 0..24 {
                    let d = scene_diff::raw(a[i], b[i], kinds[i]);
                    row[53 + i] = d;
                    row[77 + i] = scene_diff::scale(d, kinds[i]);
                }
            }
            row
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_index_the_named_fields() {
        let f = all_fields(BlockOrder::Colour, DiffDirection::Backward);
        assert_eq!(f.len(), WIDTH);
        let names = |g: &str| {
            group(g)
                .unwrap()
                .iter()
                .map(|&i| f[i].name.clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(names("gripper"), ["gripper_width", "gripper_action"]);
        assert_eq!(names("rel_action6").last().unwrap(), "rel_action_euler_z");
        assert_eq!(names("scene_diff")[0], "sdiff_sliding_door");
        assert_eq!(names("scene_diff_raw")[23], "diff_pink_block_euler_z");
        assert_eq!(
            names("joints"),
            (0..7).map(|j| format!("arm_joint_{j}")).collect::<Vec<_>>()
        );
        let n: usize = DEFAULT_GROUPS.iter().map(|g| group(g).unwrap().len()).sum();
        assert_eq!(n, 36);
    }
}
