//! The file's channels: every topic with its schema (foxglove protobuf, ROS 2 CDR), registered
//! in one order so that messages name them by index.

use std::collections::BTreeMap;

use foxglove::messages::{
    CameraCalibration, FrameTransforms, Log, PointCloud, RawImage, SceneUpdate, VoxelGrid,
};
use foxglove::Encode;

use super::{Images, Options};
use crate::msg::{scene as s3d, topics};

/// Channels in the order they are registered; messages name them by index.
pub(super) struct Channels {
    pub(super) ids: Vec<u16>,
}

#[derive(Clone, Copy)]
pub(super) enum Ch {
    RobotObs = 0,
    SceneObs,
    Actions,
    RelActions,
    Tf,
    BlockRed,
    BlockBlue,
    BlockPink,
    BlockCubes,
    TcpMarker,
    TcpPath,
    StaticCalibration,
    GripperCalibration,
    Language,
    Annotation,
    RgbStatic,
    RgbGripper,
    DepthStatic,
    DepthGripper,
    TactileRgb0,
    TactileRgb1,
    TactileDepth0,
    TactileDepth1,
}

pub(super) const IMAGE_TOPICS: [(&str, Ch); 8] = [
    ("/rgb_static", Ch::RgbStatic),
    ("/rgb_gripper", Ch::RgbGripper),
    ("/depth_static", Ch::DepthStatic),
    ("/depth_gripper", Ch::DepthGripper),
    ("/tactile/rgb_0", Ch::TactileRgb0),
    ("/tactile/rgb_1", Ch::TactileRgb1),
    ("/tactile/depth_0", Ch::TactileDepth0),
    ("/tactile/depth_1", Ch::TactileDepth1),
];

pub(super) fn register<W: std::io::Write + std::io::Seek>(
    w: &mut mcap::Writer<W>,
    opts: &Options,
) -> mcap::McapResult<Channels> {
    let js = w.add_schema(
        topics::JOINT_STATE,
        "ros2msg",
        topics::joint_state_schema().as_bytes(),
    )?;
    let ann = w.add_schema(
        topics::ANNOTATION_TYPE,
        "ros2msg",
        topics::annotation_schema().as_bytes(),
    )?;
    let proto = |w: &mut mcap::Writer<W>, s: Option<foxglove::Schema>| -> mcap::McapResult<u16> {
        let s = s.expect("foxglove messages have schemas");
        w.add_schema(&s.name, &s.encoding, &s.data)
    };
    let tf = proto(w, FrameTransforms::get_schema())?;
    let voxels = proto(w, VoxelGrid::get_schema())?;
    let cubes = proto(w, SceneUpdate::get_schema())?;
    let cloud = proto(w, PointCloud::get_schema())?;
    let calib = proto(w, CameraCalibration::get_schema())?;
    let log = proto(w, Log::get_schema())?;
    let raw = proto(w, RawImage::get_schema())?;
    let ros_image = w.add_schema(topics::IMAGE, "ros2msg", topics::image_schema().as_bytes())?;
    let none = BTreeMap::new();
    let mut ids = vec![
        w.add_channel(js, topics::ROBOT_OBS, "cdr", &none)?,
        w.add_channel(
            js,
            topics::SCENE_OBS,
            "cdr",
            &BTreeMap::from([(
                "block_order".into(),
                format!("{:?}", opts.block_order).to_lowercase(),
            )]),
        )?,
        w.add_channel(js, topics::ACTIONS, "cdr", &none)?,
        w.add_channel(js, topics::REL_ACTIONS, "cdr", &none)?,
        w.add_channel(tf, topics::TF, "protobuf", &none)?,
        w.add_channel(voxels, s3d::BLOCK_TOPICS[0], "protobuf", &none)?,
        w.add_channel(voxels, s3d::BLOCK_TOPICS[1], "protobuf", &none)?,
        w.add_channel(voxels, s3d::BLOCK_TOPICS[2], "protobuf", &none)?,
        w.add_channel(cubes, s3d::BLOCK_CUBES, "protobuf", &none)?,
        w.add_channel(cloud, s3d::TCP_MARKER, "protobuf", &none)?,
        w.add_channel(cloud, s3d::TCP_PATH, "protobuf", &none)?,
        w.add_channel(calib, s3d::STATIC_CALIBRATION, "protobuf", &none)?,
        w.add_channel(calib, s3d::GRIPPER_CALIBRATION, "protobuf", &none)?,
        w.add_channel(log, topics::LANGUAGE, "protobuf", &none)?,
        w.add_channel(ann, topics::ANNOTATION, "cdr", &none)?,
    ];
    for (i, (topic, ch)) in IMAGE_TOPICS.iter().enumerate() {
        let wanted = opts.images == Images::Raw && (i < 4 || opts.tactile);
        let depth = matches!(ch, Ch::DepthStatic | Ch::DepthGripper);
        ids.push(match (wanted, depth) {
            (false, _) => u16::MAX,
            // ROS 2 Image for the camera depth: Rerun draws it as depth (a DepthImage under the
            // camera's pinhole), which it does not for a 32FC1 RawImage; Foxglove reads both.
            (true, true) => w.add_channel(ros_image, topic, "cdr", &none)?,
            (true, false) => w.add_channel(raw, topic, "protobuf", &none)?,
        });
    }
    Ok(Channels { ids })
}
