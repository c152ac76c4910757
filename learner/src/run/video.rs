//! Videos of episodes: RGB frames encoded as GIF (the `gif` crate, always there) or MP4 (H.264 by an
//! installed `ffmpeg`, found on the PATH at run time: a file a browser plays), written as one atomic
//! output (nothing is left under the name when encoding fails).

use std::io::Write;
use std::path::Path;
use std::process::{Child, ChildStdin, Command, Stdio};

use anyhow::{Context, Result, bail};
use prc_common::output::{Existing, PendingFile};

/// The container a video's file name asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VideoFormat {
    Gif,
    Mp4,
}

impl VideoFormat {
    /// The format of `path` by its extension, checked to be writable here (MP4 needs `ffmpeg`).
    pub fn of(path: &Path) -> Result<VideoFormat> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        match ext.as_deref() {
            Some("gif") => Ok(VideoFormat::Gif),
            Some("mp4") => {
                if !ffmpeg_available() {
                    bail!(
                        "{}: an MP4 video needs ffmpeg, which is not on the PATH (Debian: apt-get install \
                         ffmpeg, or bash deploy/setup.sh --ffmpeg); a .gif needs nothing",
                        path.display()
                    );
                }
                Ok(VideoFormat::Mp4)
            }
            _ => bail!(
                "{}: a video is a .mp4 or a .gif file (the extension picks the format)",
                path.display()
            ),
        }
    }

    /// MP4 where `ffmpeg` is installed, GIF otherwise.
    pub fn best_available() -> VideoFormat {
        if ffmpeg_available() {
            VideoFormat::Mp4
        } else {
            VideoFormat::Gif
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            VideoFormat::Gif => "gif",
            VideoFormat::Mp4 => "mp4",
        }
    }
}

fn ffmpeg_available() -> bool {
    Command::new("ffmpeg")
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

enum Sink {
    Gif(gif::Encoder<std::fs::File>),
    Ffmpeg { child: Child, stdin: ChildStdin },
}

/// A video being written: frames of `width` × `height` RGB pixels (rows top to bottom) at `fps`.
pub struct VideoWriter {
    out: PendingFile,
    sink: Sink,
    width: usize,
    height: usize,
    fps: u32,
    frames: usize,
}

impl VideoWriter {
    pub fn create(
        path: &Path,
        existing: Existing,
        width: usize,
        height: usize,
        fps: u32,
    ) -> Result<VideoWriter> {
        let format = VideoFormat::of(path)?;
        if !(1..=100).contains(&fps) {
            bail!("--fps {fps}: expected 1 to 100 frames per second");
        }
        let mut out = PendingFile::create(path, existing)?;
        let sink = match format {
            VideoFormat::Gif => {
                let file = out
                    .file()
                    .try_clone()
                    .with_context(|| format!("{}: cannot write", path.display()))?;
                let mut encoder = gif::Encoder::new(file, width as u16, height as u16, &[])
                    .with_context(|| format!("{}: GIF encoder", path.display()))?;
                encoder.set_repeat(gif::Repeat::Infinite)?;
                Sink::Gif(encoder)
            }
            VideoFormat::Mp4 => {
                let mut child = Command::new("ffmpeg")
                    .args(["-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo"])
                    .args(["-pix_fmt", "rgb24", "-s", &format!("{width}x{height}")])
                    .args(["-r", &fps.to_string(), "-i", "-"])
                    // H.264 in yuv420p (what browsers play) needs even sizes: pad by one pixel if odd.
                    .args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"])
                    .args([
                        "-c:v",
                        "libx264",
                        "-pix_fmt",
                        "yuv420p",
                        "-movflags",
                        "+faststart",
                    ])
                    .args(["-f", "mp4"])
                    .arg(out.path())
                    .stdin(Stdio::piped())
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .context("start ffmpeg")?;
                let stdin = child.stdin.take().expect("piped");
                Sink::Ffmpeg { child, stdin }
            }
        };
        Ok(VideoWriter {
            out,
            sink,
            width,
            height,
            fps,
            frames: 0,
        })
    }

    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        assert_eq!(rgb.len(), self.width * self.height * 3, "a frame's size");
        let dest = self.out.dest().display().to_string();
        match &mut self.sink {
            Sink::Gif(encoder) => {
                let mut frame =
                    gif::Frame::from_rgb_speed(self.width as u16, self.height as u16, rgb, 10);
                frame.delay = (100.0 / self.fps as f64).round() as u16;
                encoder
                    .write_frame(&frame)
                    .with_context(|| format!("{dest}: write failed"))?;
            }
            Sink::Ffmpeg { stdin, .. } => stdin
                .write_all(rgb)
                .with_context(|| format!("{dest}: ffmpeg stopped taking frames"))?,
        }
        self.frames += 1;
        Ok(())
    }

    /// Ends the video and puts it in place; returns the number of frames.
    pub fn finish(self) -> Result<usize> {
        let dest = self.out.dest().display().to_string();
        match self.sink {
            Sink::Gif(encoder) => {
                encoder
                    .into_inner()
                    .with_context(|| format!("{dest}: write failed"))?;
            }
            Sink::Ffmpeg { child, stdin } => {
                drop(stdin);
                let out = child.wait_with_output().context("wait for ffmpeg")?;
                if !out.status.success() {
                    bail!(
                        "{dest}: ffmpeg failed ({}): {}",
                        out.status,
                        String::from_utf8_lossy(&out.stderr).trim()
                    );
                }
            }
        }
        self.out.commit()?;
        Ok(self.frames)
    }
}
