//! One `episode_XXXXXXX.npz` (one frame): a zip of `.npy` members, read through the central
//! directory by [`super::archive`] (numpy writes zip64 local headers), DEFLATE or STORED. Only the members a command
//! asks for are inflated, each into a buffer bounded by what a CALVIN member of that key can be.

use std::path::{Path, PathBuf};

use super::archive::{Archive, Entry};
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
    zip: Archive,
}

/// Frame id from a file name `episode_0001234.npz`.
/// The frame a file name holds: only CALVIN's own `episode_%07d.npz` spelling (seven digits,
/// more only without a leading zero). `episode_71.npz` or `episode_00000071.npz` beside
/// `episode_0000071.npz` is a stray file, as numpy and the extracted folder see it: were both
/// frame 71, an archive would read the twin where the folder reads the 7-digit file.
pub fn frame_id(file_name: &str) -> Option<u64> {
    let digits = file_name.strip_prefix("episode_")?.strip_suffix(".npz")?;
    if digits.len() < 7
        || (digits.len() > 7 && digits.starts_with('0'))
        || !digits.bytes().all(|b| b.is_ascii_digit())
    {
        return None;
    }
    digits.parse().ok()
}

/// A frame from its four state members' bytes ([`STATE`] order), each checked against its key;
/// errors name `path`.
pub fn state_frame(path: &Path, frame: u64, bufs: &[Vec<u8>]) -> Result<Frame> {
    let mut f = Frame {
        frame,
        robot_obs: [0.0; 15],
        scene_obs: [0.0; 24],
        actions: [0.0; 7],
        rel_actions: [0.0; 7],
    };
    let fill = |key: Key, buf: &[u8], out: &mut [f64]| -> Result<()> {
        let n = Npy::parse(buf)
            .map_err(|e| Error::new(path, format!("{}.npy: {}", key.name, e.detail)))?;
        key.check(&n.header).map_err(|e| Error::new(path, e))?;
        n.fill_f64(out)
            .map_err(|e| Error::new(path, format!("{}.npy: {}", key.name, e.detail)))
    };
    fill(ROBOT_OBS, &bufs[0], &mut f.robot_obs)?;
    fill(SCENE_OBS, &bufs[1], &mut f.scene_obs)?;
    fill(ACTIONS, &bufs[2], &mut f.actions)?;
    fill(REL_ACTIONS, &bufs[3], &mut f.rel_actions)?;
    Ok(f)
}

pub fn frame_file(dir: &Path, frame: u64) -> PathBuf {
    dir.join(format!("episode_{frame:07}.npz"))
}

/// The four state vectors, in [`Frame`] order: all a state-only command inflates.
pub const STATE: [Key; 4] = [ROBOT_OBS, SCENE_OBS, ACTIONS, REL_ACTIONS];

impl Npz {
    pub fn open(path: &Path) -> Result<Npz> {
        // Every frame read starts here: the one place a signal is noticed between frames.
        crate::cancel::check()?;
        Ok(Npz {
            path: path.to_path_buf(),
            zip: Archive::open(path)?,
        })
    }

    /// An npz read from elsewhere (a member of an archive); `path` names it in errors.
    pub fn with(path: &Path, zip: Archive) -> Npz {
        Npz {
            path: path.to_path_buf(),
            zip,
        }
    }

    /// Member names without `.npy`, in archive order.
    pub fn keys(&self) -> Vec<String> {
        self.zip
            .entries
            .iter()
            .map(|e| e.name.trim_end_matches(".npy").to_string())
            .collect()
    }

    /// The named members (`<name>.npy`) as stored, compressed bytes untouched, in the order
    /// asked (`--to calvin`).
    pub fn raw_members(&self, names: &[&str]) -> Result<Vec<super::archive::RawMember>> {
        let wanted = names
            .iter()
            .map(|n| self.find(n))
            .collect::<Result<Vec<_>>>()?;
        self.zip.raw_members(&wanted).map_err(|e| self.err(e))
    }

    /// Member names stored more than once (numpy reads the last; so do we).
    pub fn duplicate_members(&self) -> Vec<String> {
        self.zip
            .duplicate_names()
            .into_iter()
            .map(str::to_string)
            .collect()
    }

    fn err(&self, detail: impl Into<String>) -> Error {
        Error::new(&self.path, detail)
    }

    /// Inflate members whole (fetched together where they lie together), each refused above
    /// its key's limit before anything is allocated.
    pub fn members(&self, keys: &[Key]) -> Result<Vec<Vec<u8>>> {
        let wanted = keys
            .iter()
            .map(|k| Ok((self.find(k.name)?, k.byte_limit())))
            .collect::<Result<Vec<_>>>()?;
        self.zip.read_members(&wanted).map_err(|e| self.err(e))
    }

    /// The member `<name>.npy`, or the error naming it.
    fn find(&self, name: &str) -> Result<&Entry> {
        self.zip.npy_entry(name).ok_or_else(|| {
            self.err(format!(
                "missing member {name}.npy{}",
                self.subset_hint(name)
            ))
        })
    }

    /// For a frame that holds some of CALVIN's members but not `name` (a `--to calvin --keys`
    /// subset): which it holds, and the `--keys` that would have kept `name`.
    fn subset_hint(&self, name: &str) -> String {
        let present = self.keys();
        if present.is_empty() || !KEYS.iter().any(|k| k.name == name) {
            return String::new();
        }
        format!(
            " (the frame holds only {}: a subset, as convert --to calvin --keys writes; convert the source again with --keys {},{name})",
            present.join(", "),
            present.join(",")
        )
    }

    /// Inflate one member whole, refusing more than `limit` bytes.
    pub fn member_bytes(&mut self, name: &str, limit: u64) -> Result<Vec<u8>> {
        let e = self.find(name)?;
        let mut v = self
            .zip
            .read_members(&[(e, limit)])
            .map_err(|e| self.err(e))?;
        Ok(v.pop().expect("one member"))
    }

    /// Only the npy header of a member: inflates the first few hundred bytes, not the image.
    pub fn member_header(&mut self, name: &str) -> Result<Header> {
        let e = self.find(name)?;
        let member = &e.name;
        let pre = self
            .zip
            .member_prefix(e, npy::PREAMBLE)
            .map_err(|e| self.err(e))?;
        if pre.len() < 10 {
            return Err(self.err(format!("{member}: header truncated")));
        }
        let total = npy::header_len_from_preamble(&pre)
            .map_err(|e| self.err(format!("{member}: {}", e.detail)))?;
        let buf = self.zip.member_prefix(e, total).map_err(|e| self.err(e))?;
        if buf.len() < total {
            return Err(self.err(format!("{member}: header truncated")));
        }
        npy::parse_header(&buf[..total]).map_err(|e| self.err(format!("{member}: {}", e.detail)))
    }

    fn parse<'a>(&self, key: Key, buf: &'a [u8]) -> Result<Npy<'a>> {
        let n = Npy::parse(buf).map_err(|e| self.err(format!("{}.npy: {}", key.name, e.detail)))?;
        key.check(&n.header).map_err(|e| self.err(e))?;
        Ok(n)
    }

    /// The member bytes with the npy header checked against its key, and where its data starts.
    pub fn data_in(&self, key: Key, buf: &[u8]) -> Result<std::ops::Range<usize>> {
        let n = self.parse(key, buf)?;
        let want = n
            .header
            .count()?
            .checked_mul(n.header.item_size().unwrap_or(1))
            .ok_or_else(|| self.err(format!("{}.npy: data size overflows", key.name)))?
            as usize;
        if n.data.len() < want {
            return Err(self.err(format!(
                "{}.npy: data truncated ({} of {want} bytes)",
                key.name,
                n.data.len()
            )));
        }
        let start = buf.len() - n.data.len();
        Ok(start..start + want)
    }

    /// The data bytes of a member (after its npy header), checked against its key.
    pub fn data(&mut self, key: Key) -> Result<Vec<u8>> {
        let buf = self.member_bytes(key.name, key.byte_limit())?;
        let r = self.data_in(key, &buf)?;
        Ok(buf[r].to_vec())
    }

    /// Read and fully check any key (decodes the data, so CRC and length are verified).
    pub fn check_key(&mut self, key: Key) -> Result<()> {
        let buf = self.member_bytes(key.name, key.byte_limit())?;
        let n = self.parse(key, &buf)?;
        let r = match n.header.descr.as_str() {
            "|u1" => n.to_u8().map(|_| ()),
            "<f4" => n.to_f32().map(|_| ()),
            _ => n.to_f64().map(|_| ()),
        };
        r.map_err(|e| self.err(format!("{}.npy: {}", key.name, e.detail)))
    }

    /// A frame's state from the buffers of [`STATE`], as [`Npz::members`] returns them.
    pub fn frame_from(&self, frame: u64, bufs: &[Vec<u8>]) -> Result<Frame> {
        state_frame(&self.path, frame, bufs)
    }

    /// The four state vectors: all a state-only command needs (no image is inflated).
    pub fn frame(&mut self, frame: u64) -> Result<Frame> {
        let bufs = self.members(&STATE)?;
        self.frame_from(frame, &bufs)
    }
}

/// Read the state vectors of one frame file.
pub fn read_frame(dir: &Path, frame: u64) -> Result<Frame> {
    let path = frame_file(dir, frame);
    Npz::open(&path)?.frame(frame)
}
