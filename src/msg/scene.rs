//! The 3D scene both viewers draw from the same MCAP (docs/mcap.md, "3D"): the blocks as one
//! `foxglove.VoxelGrid` cell each in its own TF frame, the TCP as an axis triad of points in
//! frame `tcp`, the file's TCP path as one `foxglove.PointCloud` in `world`, and both cameras as
//! `foxglove.CameraCalibration` in frames connected to `world` through `/tf`. Rerun draws
//! PointCloud, VoxelGrid and CameraCalibration (+ RawImage) by default and nothing for
//! `SceneUpdate`; Lichtblick (the open-source Foxglove Studio) has no VoxelGrid and drops those
//! topics without a word. So the blocks are written twice, each for the viewers that draw it:
//! the VoxelGrids, and `/scene/blocks`, one `foxglove.SceneUpdate` of three frame-locked cubes of
//! the same size, colour and frame. Foxglove draws both, in the same place.

use foxglove::messages::packed_element_field::NumericType;
use foxglove::messages::{
    CameraCalibration, Color, CubePrimitive, FrameTransform, PackedElementField, PointCloud, Pose,
    Quaternion, SceneEntity, SceneUpdate, Timestamp, Vector3, VoxelGrid,
};

use crate::model::Scene;

pub const STATIC_CAMERA: &str = "static_camera";
pub const GRIPPER_CAMERA: &str = "gripper_camera";

/// Topics of the scene, each sent once at a file's first frame (their frames move via `/tf`).
pub const BLOCK_TOPICS: [&str; 3] = ["/scene/red_block", "/scene/blue_block", "/scene/pink_block"];
/// The same blocks as SceneUpdate cubes, for Lichtblick and Foxglove.
pub const BLOCK_CUBES: &str = "/scene/blocks";
pub const TCP_MARKER: &str = "/scene/tcp";
pub const TCP_PATH: &str = "/scene/tcp_path";
pub const STATIC_CALIBRATION: &str = "/static_camera/calibration";
pub const GRIPPER_CALIBRATION: &str = "/gripper_camera/calibration";

/// Block box sizes (m) per scene in colour order (red, blue, pink), from each scene's
/// `movable_objects` URDFs: small 0.05 cube, middle 0.07 x 0.05 x 0.05, big 0.10 x 0.05 x 0.05.
pub fn block_sizes(scene: Scene) -> [[f64; 3]; 3] {
    const S: [f64; 3] = [0.05, 0.05, 0.05];
    const M: [f64; 3] = [0.07, 0.05, 0.05];
    const B: [f64; 3] = [0.10, 0.05, 0.05];
    match scene {
        Scene::A => [M, B, S],
        Scene::B => [S, B, M],
        Scene::C => [B, S, M],
        Scene::D => [M, S, B],
    }
}

/// Block colours (sRGB 0-255, alpha) in colour order: red, blue, pink.
pub const BLOCK_RGBA: [[u8; 4]; 3] = [[230, 25, 25, 255], [25, 76, 230, 255], [255, 102, 178, 255]];

/// A pinhole camera of calvin_env: vertical field of view (degrees, as pybullet's
/// `computeProjectionMatrixFOV` takes it) and image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub fov_deg: f64,
    pub width: u32,
    pub height: u32,
}

/// `conf/cameras/cameras/static.yaml` of calvin_env (fixtures/calvin/camera_static.yaml).
pub const STATIC: Camera = Camera {
    fov_deg: 10.0,
    width: 200,
    height: 200,
};
pub const STATIC_LOOK_FROM: [f64; 3] = [2.871459009488717, -2.166602199425597, 2.555159848480571];
pub const STATIC_LOOK_AT: [f64; 3] = [
    -0.026242351159453392,
    -0.0302329882979393,
    0.3920000493526459,
];
pub const STATIC_UP: [f64; 3] = [0.4041403970338857, 0.22629790978217404, 0.8862616969685161];
/// `conf/cameras/cameras/gripper.yaml` (fixtures/calvin/camera_gripper.yaml).
pub const GRIPPER: Camera = Camera {
    fov_deg: 75.0,
    width: 84,
    height: 84,
};

impl Camera {
    /// `K`, row-major: pybullet's projection has fy = (h/2) / tan(fov/2) and square pixels;
    /// the principal point is the image centre in pixel-centre coordinates ((w-1)/2).
    pub fn k(&self) -> [f64; 9] {
        let f = (self.height as f64 / 2.0) / (self.fov_deg.to_radians() / 2.0).tan();
        let (cx, cy) = (
            (self.width as f64 - 1.0) / 2.0,
            (self.height as f64 - 1.0) / 2.0,
        );
        [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0]
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn unit(a: [f64; 3]) -> [f64; 3] {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

/// Quaternion `[x, y, z, w]` of a rotation matrix given by its columns.
pub fn quat_from_columns(c: [[f64; 3]; 3]) -> [f64; 4] {
    let m = |r: usize, k: usize| c[k][r];
    let tr = m(0, 0) + m(1, 1) + m(2, 2);
    if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            (m(2, 1) - m(1, 2)) / s,
            (m(0, 2) - m(2, 0)) / s,
            (m(1, 0) - m(0, 1)) / s,
            0.25 * s,
        ]
    } else if m(0, 0) > m(1, 1) && m(0, 0) > m(2, 2) {
        let s = (1.0 + m(0, 0) - m(1, 1) - m(2, 2)).sqrt() * 2.0;
        [
            0.25 * s,
            (m(0, 1) + m(1, 0)) / s,
            (m(0, 2) + m(2, 0)) / s,
            (m(2, 1) - m(1, 2)) / s,
        ]
    } else if m(1, 1) > m(2, 2) {
        let s = (1.0 + m(1, 1) - m(0, 0) - m(2, 2)).sqrt() * 2.0;
        [
            (m(0, 1) + m(1, 0)) / s,
            0.25 * s,
            (m(1, 2) + m(2, 1)) / s,
            (m(0, 2) - m(2, 0)) / s,
        ]
    } else {
        let s = (1.0 + m(2, 2) - m(0, 0) - m(1, 1)).sqrt() * 2.0;
        [
            (m(0, 2) + m(2, 0)) / s,
            (m(1, 2) + m(2, 1)) / s,
            0.25 * s,
            (m(1, 0) - m(0, 1)) / s,
        ]
    }
}

/// The static camera's optical frame in `world` (x right, y down, z forward, as
/// CameraCalibration wants it), from calvin_env's `computeViewMatrix(look_from, look_at, up)`:
/// forward f = look_at - look_from, right s = f x up, image up u = s x f.
pub fn static_camera_pose() -> ([f64; 3], [f64; 4]) {
    let f = unit(sub(STATIC_LOOK_AT, STATIC_LOOK_FROM));
    let s = unit(cross(f, STATIC_UP));
    let u = cross(s, f);
    let down = [-u[0], -u[1], -u[2]];
    (STATIC_LOOK_FROM, quat_from_columns([s, down, f]))
}

fn xyz(v: [f64; 3]) -> Option<Vector3> {
    Some(Vector3 {
        x: v[0],
        y: v[1],
        z: v[2],
    })
}

fn quat(q: [f64; 4]) -> Option<Quaternion> {
    Some(Quaternion {
        x: q[0],
        y: q[1],
        z: q[2],
        w: q[3],
    })
}

const IDENTITY: [f64; 4] = [0.0, 0.0, 0.0, 1.0];

/// The cameras' transforms, sent with every frame's `/tf` (the static camera does not move;
/// sending it each frame keeps it there wherever a viewer seeks): `world -> static_camera`, and
/// `tcp -> gripper_camera`. calvin_env mounts the gripper camera on the hand's camera link, whose
/// offset our configs do not hold: it is placed at the TCP, looking along the tool's z axis
/// (down at the table when the gripper points down), a documented approximation.
pub fn camera_transforms(t: Option<Timestamp>) -> [FrameTransform; 2] {
    let (p, q) = static_camera_pose();
    [
        FrameTransform {
            timestamp: t,
            parent_frame_id: "world".into(),
            child_frame_id: STATIC_CAMERA.into(),
            translation: xyz(p),
            rotation: quat(q),
        },
        FrameTransform {
            timestamp: t,
            parent_frame_id: "tcp".into(),
            child_frame_id: GRIPPER_CAMERA.into(),
            translation: xyz([0.0; 3]),
            rotation: quat(IDENTITY),
        },
    ]
}

pub fn calibration(t: Option<Timestamp>, frame_id: &str, c: Camera) -> CameraCalibration {
    let k = c.k();
    CameraCalibration {
        timestamp: t,
        frame_id: frame_id.into(),
        width: c.width,
        height: c.height,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: k.to_vec(),
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
}

fn field(name: &str, offset: u32, t: NumericType) -> PackedElementField {
    PackedElementField {
        name: name.into(),
        offset,
        r#type: t as i32,
    }
}

/// A block: one voxel of the block's size and colour, centred on its TF frame.
pub fn block(t: Option<Timestamp>, colour: usize, scene: Scene) -> VoxelGrid {
    let size = block_sizes(scene)[colour];
    let name = crate::model::COLOURS[colour];
    VoxelGrid {
        timestamp: t,
        frame_id: format!("{name}_block"),
        pose: Some(Pose {
            position: xyz([-size[0] / 2.0, -size[1] / 2.0, -size[2] / 2.0]),
            orientation: quat(IDENTITY),
        }),
        row_count: 1,
        column_count: 1,
        cell_size: xyz(size),
        slice_stride: 4,
        row_stride: 4,
        cell_stride: 4,
        fields: ["red", "green", "blue", "alpha"]
            .iter()
            .enumerate()
            .map(|(i, n)| field(n, i as u32, NumericType::Uint8))
            .collect(),
        data: BLOCK_RGBA[colour].to_vec().into(),
    }
}

/// The three blocks as one SceneUpdate: a cube per block (entity `red_block`, ...) centred on
/// its TF frame and locked to it, so that it moves with `/tf` as the VoxelGrid does.
pub fn block_cubes(t: Option<Timestamp>, scene: Scene) -> SceneUpdate {
    let entities = (0..3)
        .map(|colour| {
            let name = format!("{}_block", crate::model::COLOURS[colour]);
            let [r, g, b, a] = BLOCK_RGBA[colour].map(|c| c as f64 / 255.0);
            SceneEntity {
                timestamp: t,
                frame_id: name.clone(),
                id: name,
                lifetime: None,
                frame_locked: true,
                cubes: vec![CubePrimitive {
                    pose: Some(Pose {
                        position: xyz([0.0; 3]),
                        orientation: quat(IDENTITY),
                    }),
                    size: xyz(block_sizes(scene)[colour]),
                    color: Some(Color { r, g, b, a }),
                }],
                ..Default::default()
            }
        })
        .collect();
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

/// Points `x, y, z` (float32) with `red, green, blue, alpha` (uint8): 16 bytes a point.
fn cloud(t: Option<Timestamp>, frame_id: &str, pts: &[([f64; 3], [u8; 4])]) -> PointCloud {
    let mut data = Vec::with_capacity(pts.len() * 16);
    for (p, c) in pts {
        for v in p {
            data.extend_from_slice(&(*v as f32).to_le_bytes());
        }
        data.extend_from_slice(c);
    }
    PointCloud {
        timestamp: t,
        frame_id: frame_id.into(),
        pose: Some(Pose {
            position: xyz([0.0; 3]),
            orientation: quat(IDENTITY),
        }),
        point_stride: 16,
        fields: vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
            field("red", 12, NumericType::Uint8),
            field("green", 13, NumericType::Uint8),
            field("blue", 14, NumericType::Uint8),
            field("alpha", 15, NumericType::Uint8),
        ],
        data: data.into(),
    }
}

/// The TCP's orientation made visible: its x, y and z axes as red, green and blue dots (5 cm),
/// in frame `tcp`.
pub fn tcp_marker(t: Option<Timestamp>) -> PointCloud {
    let mut pts = vec![([0.0; 3], [255, 255, 255, 255])];
    for axis in 0..3 {
        let mut colour = [0, 0, 0, 255];
        colour[axis] = 255;
        for k in 1..=10 {
            let mut p = [0.0; 3];
            p[axis] = 0.005 * k as f64;
            pts.push((p, colour));
        }
    }
    cloud(t, "tcp", &pts)
}

/// The file's whole TCP path in `world`, sent once at its first frame (nothing grows per frame),
/// from yellow at the first frame to orange at the last.
pub fn tcp_path(t: Option<Timestamp>, path: &[[f64; 3]]) -> PointCloud {
    let n = path.len().max(2) - 1;
    let pts: Vec<_> = path
        .iter()
        .enumerate()
        .map(|(i, p)| (*p, [255, (220 - 120 * i / n) as u8, 0, 255]))
        .collect();
    cloud(t, "world", &pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
        let [x, y, z, w] = q;
        let u = [x, y, z];
        let t = cross(u, v).map(|c| 2.0 * c);
        let c = cross(u, t);
        [
            v[0] + w * t[0] + c[0],
            v[1] + w * t[1] + c[1],
            v[2] + w * t[2] + c[2],
        ]
    }

    #[test]
    fn the_static_camera_looks_at_its_target() {
        let (p, q) = static_camera_pose();
        let z = rotate(q, [0.0, 0.0, 1.0]);
        let f = unit(sub(STATIC_LOOK_AT, STATIC_LOOK_FROM));
        assert!(
            z.iter().zip(f).all(|(a, b)| (a - b).abs() < 1e-12),
            "{z:?} {f:?}"
        );
        // image "down" is minus the part of the up vector across the view (pybullet's lookAt)
        let y = rotate(q, [0.0, 1.0, 0.0]);
        let d: f64 = STATIC_UP.iter().zip(f).map(|(a, b)| a * b).sum();
        let up = unit([0, 1, 2].map(|i| STATIC_UP[i] - d * f[i]));
        assert!(
            y.iter().zip(up).all(|(a, b)| (a + b).abs() < 1e-12),
            "{y:?} {up:?}"
        );
        assert_eq!(p, STATIC_LOOK_FROM);
        // the target projects to the principal point
        let k = STATIC.k();
        assert!((k[0] - 100.0 / (5f64).to_radians().tan()).abs() < 1e-9);
        assert_eq!((k[2], k[5]), (99.5, 99.5));
    }
}
