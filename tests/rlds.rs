//! `convert --to rlds` end to end without TensorFlow (tests/rlds/ reads it with TFDS): every
//! record's framing and both CRC-32Cs, the counts against dataset_info.json's shardLengths, and
//! the files TFDS names.

mod common;
use common::*;

fn records(path: &std::path::Path) -> Vec<Vec<u8>> {
    use calvin_tool::sink::rlds::tfrecord::masked_crc;
    let b = std::fs::read(path).unwrap();
    let mut out = Vec::new();
    let mut at = 0;
    while at < b.len() {
        let len_bytes = &b[at..at + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let crc = u32::from_le_bytes(b[at + 8..at + 12].try_into().unwrap());
        assert_eq!(
            crc,
            masked_crc(len_bytes),
            "{}: length CRC at {at}",
            path.display()
        );
        let data = &b[at + 12..at + 12 + len];
        let crc = u32::from_le_bytes(b[at + 12 + len..at + 16 + len].try_into().unwrap());
        assert_eq!(
            crc,
            masked_crc(data),
            "{}: data CRC at {at}",
            path.display()
        );
        out.push(data.to_vec());
        at += 16 + len;
    }
    assert_eq!(at, b.len());
    out
}

#[test]
fn every_record_is_framed_and_counted_as_dataset_info_says() {
    let tmp = calvin_tool::testing::tempdir().unwrap();
    let out = tmp.path().join("out");
    let r = run(
        &[
            "convert",
            fixture("mini_D").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--to",
            "rlds",
            "--rlds-shard-mb",
            "0.5",
            "--quiet",
        ],
        tmp.path(),
    );
    assert_eq!(r.code, 0, "{}", r.stderr);
    let root = out.join("rlds/calvin/1.0.0");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("dataset_info.json")).unwrap()).unwrap();
    let mut episodes = 0;
    for split in info["splits"].as_array().unwrap() {
        let name = split["name"].as_str().unwrap();
        let lengths: Vec<u64> = split["shardLengths"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_str().unwrap().parse().unwrap())
            .collect();
        let mut bytes = 0;
        for (i, &n) in lengths.iter().enumerate() {
            let f = root.join(format!(
                "calvin-{name}.tfrecord-{i:05}-of-{:05}",
                lengths.len()
            ));
            let recs = records(&f);
            assert_eq!(recs.len() as u64, n, "{}", f.display());
            // a tf.train.Example: field 1 (features), length-delimited
            assert!(recs.iter().all(|r| r[0] == 0x0a));
            bytes += std::fs::metadata(&f).unwrap().len();
            episodes += n;
        }
        assert_eq!(split["numBytes"].as_str().unwrap(), bytes.to_string());
    }
    // mini_D: 13 training and 3 validation annotations
    assert_eq!(episodes, 16);
    assert!(info["splits"][0]["shardLengths"].as_array().unwrap().len() > 1);
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["rlds"]["splits"]["train"]["episodes"], 13);
}
