//! One `episode_XXXXXXX.npz` (one frame): a zip of `.npy` members, read through the central
//! directory (numpy writes zip64 local headers), DEFLATE or STORED. Only the members a command
//! asks for are inflated, each into a buffer bounded by what a CALVIN member of that key can be.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use super::npy::{self, Header, Npy};
use crate::error::{Error, Result};
use crate::model::Frame;

/// The ten keys `calvin_env`'s `save_step` writes, with their documented dtype and shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Key {
    pub name: &'static str,
    pub dtypes: &'static [&'static str],
    pub shape: &'static [u64],
}

const FLOAT: &[&str] = &["<f8", "<f4"];
pub const ACTIONS: Key = Key {
    name: "actions",
    dtypes: FLOAT,
    shape: &[7],
};
pub const REL_ACTIONS: Key = Key {
    name: "rel_actions",
    dtypes: FLOAT,
    shape: &[7],
};
pub const ROBOT_OBS: Key = Key {
    name: "robot_obs",
    dtypes: FLOAT,
    shape: &[15],
};
pub const SCENE_OBS: Key = Key {
    name: "scene_obs",
    dtypes: FLOAT,
    shape: &[24],
};
pub const RGB_STATIC: Key = Key {
    name: "rgb_static",
    dtypes: &["|u1"],
    shape: &[200, 200, 3],
};
pub const RGB_GRIPPER: Key = Key {
    name: "rgb_gripper",
    dtypes: &["|u1"],
    shape: &[84, 84, 3],
};
pub const RGB_TACTILE: Key = Key {
    name: "rgb_tactile",
    dtypes: &["|u1"],
    shape: &[160, 120, 6],
};
pub const DEPTH_STATIC: Key = Key {
    name: "depth_static",
    dtypes: &["<f4"],
    shape: &[200, 200],
};
pub const DEPTH_GRIPPER: Key = Key {
    name: "depth_gripper",
    dtypes: &["<f4"],
    shape: &[84, 84],
};
pub const DEPTH_TACTILE: Key = Key {
    name: "depth_tactile",
    dtypes: &["<f4"],
    shape: &[160, 120, 2],
};

pub const KEYS: [Key; 10] = [
    ACTIONS,
    REL_ACTIONS,
    ROBOT_OBS,
    SCENE_OBS,
    RGB_STATIC,
    RGB_GRIPPER,
    RGB_TACTILE,
    DEPTH_STATIC,
    DEPTH_GRIPPER,
    DEPTH_TACTILE,
];

impl Key {
    fn max_item(&self) -> u64 {
        if self.dtypes.contains(&"<f8") {
            8
        } else if self.dtypes.contains(&"|u1") {
            1
        } else {
            4
        }
    }
    /// Largest member a well-formed file can hold for this key; reads stop there.
    pub fn byte_limit(&self) -> u64 {
        self.shape.iter().product::<u64>() * self.max_item() + npy::MAX_HEADER as u64 + 16
    }
    /// Check a parsed header against the documented dtype and shape.
    pub fn check(&self, h: &Header) -> std::result::Result<(), String> {
        if !self.dtypes.contains(&h.descr.as_str()) {
            return Err(format!(
                "{}.npy: dtype '{}', expected {}",
                self.name,
                h.descr,
                self.dtypes
                    .iter()
                    .map(|d| format!("'{d}'"))
                    .collect::<Vec<_>>()
                    .join(" or ")
            ));
        }
        if h.shape != self.shape {
            return Err(format!(
                "{}.npy: shape {}, expected {}",
                self.name,
                h.shape_str(),
                npy::shape_str(self.shape)
            ));
        }
        if h.fortran_order && h.shape.len() > 1 {
            return Err(format!(
                "{}.npy: fortran_order arrays are not supported",
                self.name
            ));
        }
        Ok(())
    }
}

pub struct Npz {
    path: PathBuf,
    zip: zip::ZipArchive<BufReader<File>>,
}

/// Frame id from a file name `episode_0001234.npz`.
pub fn frame_id(file_name: &str) -> Option<u64> {
    let digits = file_name.strip_prefix("episode_")?.strip_suffix(".npz")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

pub fn frame_file(dir: &Path, frame: u64) -> PathBuf {
    dir.join(format!("episode_{frame:07}.npz"))
}

impl Npz {
    pub fn open(path: &Path) -> Result<Npz> {
        let f = File::open(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::new(path, "missing frame file"),
            _ => Error::new(path, format!("cannot open: {e}")),
        })?;
        let zip = zip::ZipArchive::new(BufReader::with_capacity(64 * 1024, f))
            .map_err(|e| Error::new(path, format!("not a readable npz (zip): {e}")))?;
        Ok(Npz {
            path: path.to_path_buf(),
            zip,
        })
    }

    /// Member names without `.npy`, in archive order.
    pub fn keys(&self) -> Vec<String> {
        self.zip
            .file_names_raw()
            .map(|n| {
                String::from_utf8_lossy(n)
                    .trim_end_matches(".npy")
                    .to_string()
            })
            .collect()
    }

    fn err(&self, detail: impl Into<String>) -> Error {
        Error::new(&self.path, detail)
    }

    /// Inflate one member whole, refusing more than `limit` bytes (checked while reading,
    /// so a lying size field cannot make us allocate).
    pub fn member_bytes(&mut self, name: &str, limit: u64) -> Result<Vec<u8>> {
        let member = format!("{name}.npy");
        let path = self.path.clone();
        let mut entry = match self.zip.by_name(&member) {
            Ok(e) => e,
            Err(zip::result::ZipError::FileNotFound) => {
                return Err(Error::new(&path, format!("missing member {member}")))
            }
            Err(e) => return Err(Error::new(&path, format!("{member}: {e}"))),
        };
        let declared = entry.size();
        if declared > limit {
            return Err(Error::new(
                &path,
                format!("{member}: {declared} bytes, more than a CALVIN {name} can hold ({limit})"),
            ));
        }
        let mut buf = Vec::with_capacity(declared as usize);
        (&mut entry)
            .take(limit + 1)
            .read_to_end(&mut buf)
            .map_err(|e| Error::new(&path, format!("{member}: corrupt data: {e}")))?;
        if buf.len() as u64 > limit {
            return Err(Error::new(
                &path,
                format!("{member}: more than {limit} bytes"),
            ));
        }
        Ok(buf)
    }

    /// Only the npy header of a member: inflates the first few hundred bytes, not the image.
    pub fn member_header(&mut self, name: &str) -> Result<Header> {
        let member = format!("{name}.npy");
        let path = self.path.clone();
        let mut entry = self
            .zip
            .by_name(&member)
            .map_err(|e| Error::new(&path, format!("{member}: {e}")))?;
        let mut pre = [0u8; npy::PREAMBLE];
        entry
            .read_exact(&mut pre[..10])
            .map_err(|e| Error::new(&path, format!("{member}: {e}")))?;
        if pre[6] != 1 {
            entry
                .read_exact(&mut pre[10..])
                .map_err(|e| Error::new(&path, format!("{member}: {e}")))?;
        }
        let total = npy::header_len_from_preamble(&pre)
            .map_err(|e| Error::new(&path, format!("{member}: {}", e.detail)))?;
        let have = if pre[6] == 1 { 10 } else { 12 };
        let mut buf = pre[..have].to_vec();
        buf.resize(total, 0);
        entry
            .read_exact(&mut buf[have..])
            .map_err(|e| Error::new(&path, format!("{member}: header truncated: {e}")))?;
        npy::parse_header(&buf).map_err(|e| Error::new(&path, format!("{member}: {}", e.detail)))
    }

    /// A member checked against its key, as f64.
    pub fn vector(&mut self, key: Key) -> Result<Vec<f64>> {
        let buf = self.member_bytes(key.name, key.byte_limit())?;
        let n =
            Npy::parse(&buf).map_err(|e| self.err(format!("{}.npy: {}", key.name, e.detail)))?;
        key.check(&n.header).map_err(|e| self.err(e))?;
        n.to_f64()
            .map_err(|e| self.err(format!("{}.npy: {}", key.name, e.detail)))
    }

    /// The data bytes of a member (after its npy header), checked against its key.
    pub fn data(&mut self, key: Key) -> Result<Vec<u8>> {
        let buf = self.member_bytes(key.name, key.byte_limit())?;
        let n =
            Npy::parse(&buf).map_err(|e| self.err(format!("{}.npy: {}", key.name, e.detail)))?;
        key.check(&n.header).map_err(|e| self.err(e))?;
        let want = (n.header.count()? * n.header.item_size().unwrap_or(1)) as usize;
        if n.data.len() < want {
            return Err(self.err(format!(
                "{}.npy: data truncated ({} of {want} bytes)",
                key.name,
                n.data.len()
            )));
        }
        Ok(n.data[..want].to_vec())
    }

    /// Read and fully check any key (decodes the data, so CRC and length are verified).
    pub fn check_key(&mut self, key: Key) -> Result<()> {
        let buf = self.member_bytes(key.name, key.byte_limit())?;
        let n =
            Npy::parse(&buf).map_err(|e| self.err(format!("{}.npy: {}", key.name, e.detail)))?;
        key.check(&n.header).map_err(|e| self.err(e))?;
        let r = match n.header.descr.as_str() {
            "|u1" => n.to_u8().map(|_| ()),
            "<f4" => n.to_f32().map(|_| ()),
            _ => n.to_f64().map(|_| ()),
        };
        r.map_err(|e| self.err(format!("{}.npy: {}", key.name, e.detail)))
    }

    /// The four state vectors: all a state-only command needs (no image is inflated).
    pub fn frame(&mut self, frame: u64) -> Result<Frame> {
        let mut f = Frame {
            frame,
            robot_obs: [0.0; 15],
            scene_obs: [0.0; 24],
            actions: [0.0; 7],
            rel_actions: [0.0; 7],
        };
        f.robot_obs.copy_from_slice(&self.vector(ROBOT_OBS)?);
        f.scene_obs.copy_from_slice(&self.vector(SCENE_OBS)?);
        f.actions.copy_from_slice(&self.vector(ACTIONS)?);
        f.rel_actions.copy_from_slice(&self.vector(REL_ACTIONS)?);
        Ok(f)
    }
}

/// Read the state vectors of one frame file.
pub fn read_frame(dir: &Path, frame: u64) -> Result<Frame> {
    let path = frame_file(dir, frame);
    Npz::open(&path)?.frame(frame)
}
