//! Camera frames to mp4 through an `ffmpeg` process (Debian's package, found on PATH): raw rgb24
//! frames go down its stdin, one process per video file.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use crate::error::{Error, IoContext, Result};
use crate::sink::temp_name;

/// Codec and quality (`--video-*`); the defaults are LeRobot's own.
#[derive(Debug, Clone, serde::Serialize)]
pub struct VideoOptions {
    pub codec: String,
    pub pix_fmt: String,
    pub crf: u32,
    pub gop: u32,
    /// libsvtav1's speed preset (LeRobot: 12); other codecs take ffmpeg's `-preset` name.
    pub preset: Option<String>,
}

const MISSING: &str = "ffmpeg not found on PATH: videos are encoded by ffmpeg (Debian: apt-get \
                       install ffmpeg); --images none writes a state-only dataset";

/// Fail before reading a frame when ffmpeg cannot run at all.
pub fn check_ffmpeg() -> Result<()> {
    match Command::new("ffmpeg")
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
    {
        Ok(s) if s.success() => Ok(()),
        Ok(s) => Err(Error::msg(format!(
            "`ffmpeg -version` failed ({s}): {MISSING}"
        ))),
        Err(_) => Err(Error::msg(MISSING)),
    }
}

/// One mp4 being encoded under its temporary name.
pub struct Encoder {
    path: PathBuf,
    tmp: PathBuf,
    child: Option<Child>,
    stdin: Option<ChildStdin>,
    stderr: Option<std::thread::JoinHandle<Vec<u8>>>,
    frame_bytes: usize,
    pub frames: u64,
}

impl Encoder {
    /// `depth`: frames are 12-bit depth codes (`gray12le`), encoded as upstream LeRobot encodes
    /// depth (HEVC Main 12, lossless; src/sink/lerobot/depth.rs), whatever the RGB options.
    pub fn start(
        path: &Path,
        width: u32,
        height: u32,
        fps: u32,
        o: &VideoOptions,
        depth: bool,
    ) -> Result<Encoder> {
        let tmp = temp_name(path);
        let mut cmd = Command::new("ffmpeg");
        let input = if depth {
            super::depth::PIX_FMT
        } else {
            "rgb24"
        };
        cmd.args(["-hide_banner", "-loglevel", "error", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", input])
            .args(["-s", &format!("{width}x{height}"), "-r", &fps.to_string()])
            .args(["-i", "pipe:0", "-an"]);
        if depth {
            cmd.args([
                "-c:v",
                super::depth::CODEC,
                "-pix_fmt",
                super::depth::PIX_FMT,
            ])
            .args([
                "-g",
                &o.gop.to_string(),
                "-x265-params",
                "lossless=1:bframes=0:log-level=error",
            ]);
        } else {
            cmd.args(["-c:v", &o.codec, "-pix_fmt", &o.pix_fmt]).args([
                "-g",
                &o.gop.to_string(),
                "-crf",
                &o.crf.to_string(),
            ]);
            match (&o.preset, o.codec.as_str()) {
                (Some(p), _) => {
                    cmd.args(["-preset", p]);
                }
                (None, "libsvtav1") => {
                    cmd.args(["-preset", "12"]);
                }
                _ => {}
            }
        }
        // One tick a frame: segments joined by the concat demuxer keep exact k / 30 s timestamps
        // (at ffmpeg's default 1/15360 each join drifts by ~10 ticks, past LeRobot's 1e-4 s).
        cmd.args(["-video_track_timescale", &fps.to_string(), "-f", "mp4"])
            .arg(&tmp);
        // Its own process group: a Ctrl-C in the terminal reaches calvin-tool alone, which stops
        // cleanly (src/cancel.rs) and then ends ffmpeg itself (Drop), instead of ffmpeg dying first.
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|_| Error::new(path, MISSING))?;
        // A forced stop (a second Ctrl-C) kills its group before removing the staging folder.
        crate::cancel::register_child(child.id());
        let stdin = child.stdin.take();
        let mut err = child.stderr.take().expect("piped");
        // Drained all along so that a chatty ffmpeg never blocks on a full pipe.
        let stderr = std::thread::spawn(move || {
            let mut buf = Vec::new();
            let _ = err.read_to_end(&mut buf);
            buf
        });
        Ok(Encoder {
            path: path.to_path_buf(),
            tmp,
            child: Some(child),
            stdin,
            stderr: Some(stderr),
            frame_bytes: (width * height * if depth { 2 } else { 3 }) as usize,
            frames: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        assert_eq!(rgb.len(), self.frame_bytes, "frame size");
        let r = self.stdin.as_mut().expect("open").write_all(rgb);
        if r.is_err() {
            // ffmpeg went away: its own words say why.
            return Err(self.failure("stopped reading frames"));
        }
        self.frames += 1;
        Ok(())
    }

    /// Close the input, wait for ffmpeg, and move the file into place.
    pub fn finish(mut self) -> Result<u64> {
        drop(self.stdin.take());
        let child = self.child.take().expect("running");
        let status = wait(child).at(&self.tmp)?;
        if !status.success() {
            let e = self.failure(&format!("exited with {status}"));
            return Err(e);
        }
        std::fs::rename(&self.tmp, &self.path).at(&self.path)?;
        Ok(std::fs::metadata(&self.path).at(&self.path)?.len())
    }

    fn failure(&mut self, what: &str) -> Error {
        drop(self.stdin.take());
        let status = self.child.take().map(wait);
        let text = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .map(|b| String::from_utf8_lossy(&b).trim().to_string())
            .unwrap_or_default();
        let tail: String = {
            let lines: Vec<&str> = text.lines().collect();
            lines[lines.len().saturating_sub(5)..].join(" | ")
        };
        let status = match status {
            Some(Ok(s)) => format!(" ({s})"),
            _ => String::new(),
        };
        Error::new(
            &self.path,
            format!("ffmpeg {what}{status} after {} frames: {tail}", self.frames),
        )
    }
}

/// Reap a child and forget its process group.
fn wait(mut c: Child) -> std::io::Result<std::process::ExitStatus> {
    let r = c.wait();
    crate::cancel::unregister_child(c.id());
    r
}

/// An encoder dropped before `finish` (an error elsewhere) is stopped and its file removed.
impl Drop for Encoder {
    fn drop(&mut self) {
        drop(self.stdin.take());
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = wait(c);
        }
        let _ = std::fs::remove_file(&self.tmp);
    }
}

/// Join mp4 segments of one stream (same codec and size) into `dst` without re-encoding:
/// ffmpeg's concat demuxer, stream copy; deterministic for the same segments.
pub fn concat(parts: &[PathBuf], dst: &Path) -> Result<()> {
    let tmp = temp_name(dst);
    let list = temp_name(&dst.with_extension("txt"));
    let mut text = String::new();
    for p in parts {
        let abs = std::path::absolute(p).at(p)?;
        // the concat list's quoting: ' closes, \' is a literal quote
        text += &format!(
            "file '{}'\n",
            abs.display().to_string().replace('\'', "'\\''")
        );
    }
    crate::fsx::write_new(&list, text.as_bytes())?;
    let mut cmd = Command::new("ffmpeg");
    cmd.args(["-hide_banner", "-loglevel", "error", "-y"])
        .args(["-f", "concat", "-safe", "0", "-i"])
        .arg(&list)
        .args(["-map", "0:v", "-c", "copy", "-video_track_timescale", "30"])
        .args(["-f", "mp4"])
        .arg(&tmp);
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    let child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|_| Error::new(dst, MISSING))?;
    crate::cancel::register_child(child.id());
    let pid = child.id();
    let out = child.wait_with_output();
    crate::cancel::unregister_child(pid);
    let _ = std::fs::remove_file(&list);
    let out = out.at(dst)?;
    if !out.status.success() {
        let _ = std::fs::remove_file(&tmp);
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(Error::new(
            dst,
            format!(
                "ffmpeg could not join {} segments ({}): {}",
                parts.len(),
                out.status,
                err.trim().lines().last().unwrap_or("")
            ),
        ));
    }
    std::fs::rename(&tmp, dst).at(dst)
}

/// What `ffprobe` reports of a finished file's video stream: LeRobot's `info` block.
pub fn probe(
    path: &Path,
    o: &VideoOptions,
    width: u32,
    height: u32,
    fps: u32,
    depth: bool,
) -> serde_json::Value {
    let reported = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0"])
        .args([
            "-show_entries",
            "stream=codec_name,pix_fmt",
            "-of",
            "csv=p=0",
        ])
        .arg(path)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let (codec, pix_fmt) = match reported.as_deref().and_then(|s| s.split_once(',')) {
        Some((c, p)) => (c.to_string(), p.to_string()),
        None if depth => ("hevc".into(), super::depth::PIX_FMT.into()),
        None => (o.codec.clone(), o.pix_fmt.clone()),
    };
    let v = serde_json::json!({
        "video.height": height,
        "video.width": width,
        "video.codec": codec,
        "video.pix_fmt": pix_fmt,
        "video.is_depth_map": false,
        "video.fps": fps,
        "video.channels": 3,
        "has_audio": false,
    });
    if depth {
        super::depth::info(v)
    } else {
        v
    }
}
