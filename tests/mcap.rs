//! MCAP: every written file read back (summary, chunk CRCs), counts and values equal to the npz;
//! MCAP as a source gives the same Parquet as the npz path; a corrupt file is a clear error.

mod common;
use common::*;

use std::collections::HashMap;
use std::fs::File;

use calvin_tool::derive::pose::quat_from_euler;
use calvin_tool::msg::cdr;
use calvin_tool::source::calvin::npz::{self, Npz};
use calvin_tool::source::Dataset;
use foxglove::messages::{FrameTransforms, Log, RawImage};
use foxglove::Decode;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

fn convert(args: &[&str]) -> (calvin_tool::testing::TempDir, std::path::PathBuf) {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let out = tmp.path().join("out");
    let mut a = vec!["convert"];
    a.extend_from_slice(args);
    a.extend(["--out", out.to_str().unwrap()]);
    let r = run(&a, tmp.path());
    assert_eq!(r.code, 0, "{}", r.stderr);
    (tmp, out)
}

#[test]
fn every_file_reads_back_with_counts_and_values_equal() {
    let ds_path = fixture("mini_D");
    let (_tmp, out) = convert(&[
        ds_path.to_str().unwrap(),
        "--to",
        "mcap",
        "--mcap-max-frames",
        "50",
    ]);
    let ds = Dataset::open(&ds_path, &Default::default()).unwrap();
    let mut files = 0;
    for split in &ds.splits {
        let dir = split.dir.clone();
        let anns = &split.lang_folder("lang_annotations").unwrap().annotations;
        for ep in &split.episodes {
            let mut first = ep.start;
            while first <= ep.end {
                let last = (first + 49).min(ep.end);
                let path = out.join(format!(
                    "mcap/{}/episode_{first:07}_{last:07}.mcap",
                    split.name
                ));
                let buf =
                    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                let summary = mcap::Summary::read(&buf).unwrap().expect("summary section");
                let stats = summary.stats.as_ref().expect("statistics");
                let mut counts: HashMap<String, u64> = HashMap::new();
                let n = last - first + 1;
                let stream = mcap::MessageStream::new_with_options(
                    &buf,
                    mcap::read::Options::ValidateChunkCrcs.into(),
                )
                .unwrap();
                for m in stream {
                    let m = m.unwrap();
                    *counts.entry(m.channel.topic.clone()).or_default() += 1;
                    let frame = m.sequence as u64;
                    assert!(first <= frame && frame <= last);
                    assert_eq!(
                        (m.log_time, m.publish_time),
                        (frame * 100_000_000 / 3, frame * 100_000_000 / 3)
                    );
                    let f = npz::read_frame(&dir, frame).unwrap();
                    match m.channel.topic.as_str() {
                        "/robot_obs" => {
                            let (names, v) = cdr::read_joint_state(&m.data).unwrap();
                            assert_eq!(names[3], "tcp_euler_x");
                            assert_eq!(v, f.robot_obs.to_vec());
                        }
                        "/scene_obs" => assert_eq!(
                            cdr::read_joint_state(&m.data).unwrap().1,
                            f.so(ep.scene, calvin_tool::model::BlockOrder::Colour)
                                .to_vec()
                        ),
                        "/actions" => assert_eq!(
                            cdr::read_joint_state(&m.data).unwrap().1,
                            f.actions.to_vec()
                        ),
                        "/rel_actions" => assert_eq!(
                            cdr::read_joint_state(&m.data).unwrap().1,
                            f.rel_actions.to_vec()
                        ),
                        "/tf" => {
                            let tf = FrameTransforms::decode(&m.data[..]).unwrap();
                            let tcp = &tf.transforms[0];
                            assert_eq!(
                                (tcp.parent_frame_id.as_str(), tcp.child_frame_id.as_str()),
                                ("world", "tcp")
                            );
                            let t = tcp.translation.as_ref().unwrap();
                            assert_eq!(
                                [t.x, t.y, t.z],
                                [f.robot_obs[0], f.robot_obs[1], f.robot_obs[2]]
                            );
                            let q = tcp.rotation.as_ref().unwrap();
                            assert_eq!(
                                [q.x, q.y, q.z, q.w],
                                quat_from_euler(f.robot_obs[3], f.robot_obs[4], f.robot_obs[5])
                            );
                            assert_eq!(
                                tf.transforms
                                    .iter()
                                    .map(|t| t.child_frame_id.as_str())
                                    .collect::<Vec<_>>(),
                                [
                                    "tcp",
                                    "red_block",
                                    "blue_block",
                                    "pink_block",
                                    "static_camera",
                                    "gripper_camera"
                                ]
                            );
                        }
                        "/rgb_static" => {
                            let img = RawImage::decode(&m.data[..]).unwrap();
                            assert_eq!(
                                (img.width, img.height, img.encoding.as_str(), img.step),
                                (200, 200, "rgb8", 600)
                            );
                            let want = Npz::open(&npz::frame_file(&dir, frame))
                                .unwrap()
                                .data(npz::RGB_STATIC)
                                .unwrap();
                            assert_eq!(&img.data[..], &want[..]);
                        }
                        "/depth_gripper" => {
                            // sensor_msgs/msg/Image (CDR): Rerun's DepthImage
                            let img = calvin_tool::msg::cdr::read_image(&m.data).unwrap();
                            assert_eq!(
                                (
                                    img.stamp_ns,
                                    img.frame_id.as_str(),
                                    img.height,
                                    img.width,
                                    img.encoding.as_str(),
                                    img.step
                                ),
                                (m.log_time, "gripper_camera", 84, 84, "32FC1", 336)
                            );
                            let px = img.data;
                            let want = Npz::open(&npz::frame_file(&dir, frame))
                                .unwrap()
                                .data(npz::DEPTH_GRIPPER)
                                .unwrap();
                            assert_eq!(px, &want[..]);
                        }
                        "/language" => {
                            let log = Log::decode(&m.data[..]).unwrap();
                            let a = anns.iter().find(|a| a.index == log.line as usize).unwrap();
                            assert_eq!((a.start, log.name.as_str()), (frame, a.task.as_str()));
                        }
                        "/language/annotation" => {
                            let msg = cdr::read_annotation(&m.data).unwrap();
                            let a = anns.iter().find(|a| a.index == msg.index as usize).unwrap();
                            assert_eq!(
                                (
                                    msg.start as u64,
                                    msg.end as u64,
                                    msg.task.as_str(),
                                    msg.instruction.as_str()
                                ),
                                (a.start, a.end, a.task.as_str(), a.instruction.as_str())
                            );
                            assert_eq!(Some(msg.embedding), a.embedding);
                        }
                        _ => {}
                    }
                }
                for t in [
                    "/robot_obs",
                    "/scene_obs",
                    "/actions",
                    "/rel_actions",
                    "/tf",
                    "/rgb_static",
                    "/rgb_gripper",
                    "/depth_static",
                    "/depth_gripper",
                ] {
                    assert_eq!(counts.get(t).copied(), Some(n), "{t} in {}", path.display());
                }
                // The 3D scene: sent once per file (its frames move through /tf).
                for t in [
                    "/scene/red_block",
                    "/scene/blue_block",
                    "/scene/pink_block",
                    "/scene/blocks",
                    "/scene/tcp",
                    "/scene/tcp_path",
                    "/static_camera/calibration",
                    "/gripper_camera/calibration",
                ] {
                    assert_eq!(counts.get(t).copied(), Some(1), "{t} in {}", path.display());
                }
                assert_eq!(counts.get("/scene"), None);
                let starting = anns
                    .iter()
                    .filter(|a| first <= a.start && a.start <= last)
                    .count() as u64;
                assert_eq!(counts.get("/language").copied().unwrap_or(0), starting);
                assert_eq!(counts.values().sum::<u64>(), stats.message_count);
                for (id, c) in &summary.channels {
                    assert_eq!(
                        stats.channel_message_counts.get(id).copied().unwrap_or(0),
                        counts.get(&c.topic).copied().unwrap_or(0)
                    );
                }
                let meta = mcap::read::metadata(&buf, &summary.metadata_indexes[0]).unwrap();
                assert_eq!(meta.name, "calvin.recording");
                assert_eq!(meta.metadata["episode_first_frame"], ep.start.to_string());
                assert_eq!(meta.metadata["first_frame"], first.to_string());
                let att = mcap::read::attachment(&buf, &summary.attachment_indexes[0]).unwrap();
                assert_eq!(att.name, "statistics.yaml");
                assert_eq!(
                    &att.data[..],
                    &std::fs::read(dir.join("statistics.yaml")).unwrap()[..]
                );
                files += 1;
                first = last + 1;
            }
        }
    }
    assert_eq!(
        files, 9,
        "episodes of 80, 40, 80 (training) and 70, 70 (validation) frames in 50-frame slices"
    );
}

fn batches(path: &std::path::Path) -> Vec<arrow::array::RecordBatch> {
    let b = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
    b.build().unwrap().map(|b| b.unwrap()).collect()
}

#[test]
fn npz_to_mcap_to_parquet_equals_npz_to_parquet() {
    for ds in ["mini_D", "mini_ABC"] {
        let (_t1, direct) = convert(&[
            fixture(ds).to_str().unwrap(),
            "--images",
            "none",
            "--mcap-max-frames",
            "30",
        ]);
        let (_t2, via) = convert(&[direct.join("mcap").to_str().unwrap(), "--to", "parquet"]);
        let tables = files(&direct.join("parquet"));
        assert_eq!(tables, files(&via.join("parquet")), "{ds}");
        assert!(tables.len() >= 3, "{tables:?}");
        for t in &tables {
            let (a, b) = (
                batches(&direct.join("parquet").join(t)),
                batches(&via.join("parquet").join(t)),
            );
            assert_eq!(a, b, "{ds}: {t}");
        }
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(via.join("manifest.json")).unwrap())
                .unwrap();
        assert_eq!(m["source_format"], "calvin-tool-mcap");
    }
}

#[test]
fn a_corrupt_mcap_is_a_clear_error() {
    let (tmp, out) = convert(&[
        fixture("mini_ABC").to_str().unwrap(),
        "--to",
        "mcap",
        "--images",
        "none",
    ]);
    let path = out.join("mcap/training/episode_0000100_0000149.mcap");
    let mut buf = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    let chunk = &summary.chunk_indexes[0];
    // The chunk's uncompressed CRC (opcode, length, start/end time, size, then the CRC): the
    // data still inflates, and only the CRC check can tell.
    let crc = (chunk.chunk_start_offset + 1 + 8 + 24) as usize;
    buf[crc] ^= 0xff;
    std::fs::write(&path, &buf).unwrap();
    let r = run(
        &["validate", out.join("mcap").to_str().unwrap()],
        tmp.path(),
    );
    assert_eq!(r.code, 1, "{}{}", r.stdout, r.stderr);
    assert!(
        r.stdout.contains("episode_0000100_0000149.mcap: MCAP"),
        "{}",
        r.stdout
    );
    let r = run(
        &[
            "convert",
            out.join("mcap").to_str().unwrap(),
            "--to",
            "parquet",
            "--out",
            tmp.path().join("o2").to_str().unwrap(),
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("episode_0000100_0000149.mcap"),
        "{}",
        r.stderr
    );
    // a truncated file too
    std::fs::write(&path, &buf[..buf.len() / 3]).unwrap();
    let r = run(
        &["validate", out.join("mcap").to_str().unwrap()],
        tmp.path(),
    );
    assert_ne!(r.code, 0);
    assert!(format!("{}{}", r.stdout, r.stderr).contains("episode_0000100_0000149.mcap"));
}

#[test]
fn tactile_sensors_are_split_from_calvins_stacked_channels() {
    let ds = fixture("mini_ABC");
    let (_tmp, out) = convert(&[
        ds.to_str().unwrap(),
        "--to",
        "mcap",
        "--tactile",
        "--mcap-max-frames",
        "5",
    ]);
    let buf = std::fs::read(out.join("mcap/training/episode_0000000_0000004.mcap")).unwrap();
    let stream =
        mcap::MessageStream::new_with_options(&buf, mcap::read::Options::ValidateChunkCrcs.into())
            .unwrap();
    let mut seen = 0;
    for m in stream {
        let m = m.unwrap();
        let (sensor, key, px) = match m.channel.topic.as_str() {
            "/tactile/rgb_0" => (0, npz::RGB_TACTILE, 3),
            "/tactile/rgb_1" => (1, npz::RGB_TACTILE, 3),
            "/tactile/depth_0" => (0, npz::DEPTH_TACTILE, 4),
            "/tactile/depth_1" => (1, npz::DEPTH_TACTILE, 4),
            _ => continue,
        };
        let img = RawImage::decode(&m.data[..]).unwrap();
        assert_eq!(
            (img.width, img.height, img.step),
            (120, 160, 120 * px as u32)
        );
        let all = Npz::open(&npz::frame_file(&ds.join("training"), m.sequence as u64))
            .unwrap()
            .data(key)
            .unwrap();
        // CALVIN stacks the sensors on the channel axis: pixel p holds sensor 0 then sensor 1
        let want: Vec<u8> = all
            .chunks_exact(2 * px)
            .flat_map(|p| p[sensor * px..(sensor + 1) * px].to_vec())
            .collect();
        assert_eq!(&img.data[..], &want[..], "{}", m.channel.topic);
        seen += 1;
    }
    assert_eq!(seen, 5 * 4);
}
