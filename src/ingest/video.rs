//! Camera frames out of MP4 files, decoded by FFmpeg's own libraries (libavformat,
//! libavcodec, libswscale through `ffmpeg-next`): AV1 (LeRobot's default, libsvtav1-encoded,
//! decoded by libdav1d), H.264, HEVC, whatever the system's FFmpeg decodes.
//!
//! Frames are picked as LeRobot picks them (`decode_video_frames`, lerobot 0.4.4): seek to
//! the key frame at or before the first wanted time, decode forward, and give each wanted
//! time the decoded frame whose presentation time is nearest (ties: the earlier frame),
//! refused when that frame is `tolerance_s` or more away. The colour conversion is
//! libswscale's YUV → RGB24 with bilinear filtering at the source size, what PyAV's
//! `to_ndarray(format="rgb24")` (LeRobot's decoder) does.

use std::path::{Path, PathBuf};
use std::sync::Once;

use ffmpeg::format::Pixel;
use ffmpeg::software::scaling;
use ffmpeg::util::frame::video::Video as Frame;
use ffmpeg_next as ffmpeg;
use image::RgbImage;

/// Why frames could not be had from a video. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{}: cannot open: {reason}", path.display())]
    Open { path: PathBuf, reason: String },
    #[error("{}: no video stream", path.display())]
    NoVideoStream { path: PathBuf },
    #[error("{}: undecodable video stream ({codec}): {reason}", path.display())]
    Undecodable {
        path: PathBuf,
        codec: String,
        reason: String,
    },
    #[error("{}: no frame within {tolerance_s} s of {wanted:.6} s (the nearest is at {nearest:.6} s)", path.display())]
    NoFrameNear {
        path: PathBuf,
        wanted: f64,
        nearest: f64,
        tolerance_s: f64,
    },
    #[error("{}: the video ends at {last:.6} s, before the frame wanted at {wanted:.6} s: it is shorter than its episode", path.display())]
    TooShort {
        path: PathBuf,
        wanted: f64,
        last: f64,
    },
}

impl VideoError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            VideoError::Open { path, .. }
            | VideoError::NoVideoStream { path }
            | VideoError::Undecodable { path, .. }
            | VideoError::NoFrameNear { path, .. }
            | VideoError::TooShort { path, .. } => path,
        }
    }
}

/// Initialises FFmpeg once per process and quiets its log to errors (its warnings would
/// interleave with the progress bar).
fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Registers nothing since FFmpeg 4; kept for older libraries. Its error is ignored:
        // a failure here shows again, named, when the file is opened.
        let _ = ffmpeg::init();
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Error);
    });
}

/// How one file was decoded.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DecodeStats {
    /// Frames the decoder produced (the key frame before the first wanted one onwards).
    pub decoded: usize,
    /// Frames converted to RGB (the wanted ones).
    pub converted: usize,
}

/// A video file opened for decoding: its demuxer, its best video stream and a decoder for
/// it with `threads` frame threads (0: FFmpeg's choice).
struct Opened {
    input: ffmpeg::format::context::Input,
    stream_index: usize,
    time_base: ffmpeg::Rational,
    codec: String,
    decoder: ffmpeg::decoder::Video,
}

impl Opened {
    fn open(path: &Path, threads: usize) -> Result<Opened, VideoError> {
        init();
        let input = ffmpeg::format::input(path).map_err(|e| VideoError::Open {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let (stream_index, time_base, parameters) = {
            let stream = input
                .streams()
                .best(ffmpeg::media::Type::Video)
                .ok_or_else(|| VideoError::NoVideoStream {
                    path: path.to_path_buf(),
                })?;
            (stream.index(), stream.time_base(), stream.parameters())
        };
        let codec = ffmpeg::codec::decoder::find(parameters.id())
            .map(|c| c.name().to_string())
            .unwrap_or_else(|| format!("{:?}", parameters.id()));
        let undecodable = |reason: String| VideoError::Undecodable {
            path: path.to_path_buf(),
            codec: codec.clone(),
            reason,
        };
        let mut context = ffmpeg::codec::context::Context::from_parameters(parameters)
            .map_err(|e| undecodable(e.to_string()))?;
        context.set_threading(ffmpeg::threading::Config {
            kind: ffmpeg::threading::Type::Frame,
            count: threads,
            ..Default::default()
        });
        let decoder = context
            .decoder()
            .video()
            .map_err(|e| undecodable(e.to_string()))?;
        Ok(Opened {
            input,
            stream_index,
            time_base,
            codec,
            decoder,
        })
    }
}

/// The frames nearest the presentation times `wanted` (seconds, ascending) of the video at
/// `path`, as RGB, one per wanted time; `threads` decoder threads (0: FFmpeg's choice).
pub fn frames_at(
    path: &Path,
    wanted: &[f64],
    tolerance_s: f64,
    threads: usize,
) -> Result<(Vec<RgbImage>, DecodeStats), VideoError> {
    let mut images = Vec::with_capacity(wanted.len());
    let stats = each_frame_at(path, wanted, tolerance_s, threads, &mut |img| {
        images.push(img);
        true
    })?;
    Ok((images, stats))
}

/// [`frames_at`], handing each frame to `on_frame` as soon as it is decided (in the order of
/// `wanted`), so that a long episode is never held whole; `on_frame` returning false stops.
pub fn each_frame_at(
    path: &Path,
    wanted: &[f64],
    tolerance_s: f64,
    threads: usize,
    on_frame: &mut dyn FnMut(RgbImage) -> bool,
) -> Result<DecodeStats, VideoError> {
    let mut stats = DecodeStats::default();
    if wanted.is_empty() {
        return Ok(stats);
    }
    let Opened {
        mut input,
        stream_index,
        time_base,
        codec: codec_name,
        mut decoder,
    } = Opened::open(path, threads)?;
    let undecodable = |reason: String| VideoError::Undecodable {
        path: path.to_path_buf(),
        codec: codec_name.clone(),
        reason,
    };
    let seconds = |pts: i64| {
        pts as f64 * f64::from(time_base.numerator()) / f64::from(time_base.denominator())
    };
    // Seek in AV_TIME_BASE (µs) units to the key frame at or before the first wanted time.
    // A file that cannot seek is decoded from its start, which gives the same frames.
    let first_us = (wanted[0] * 1e6).floor() as i64;
    if first_us > 0 {
        let _ = input.seek(first_us, ..first_us);
    }

    let mut picker = Picker::new(path, wanted, tolerance_s, on_frame);
    let mut scaler: Option<scaling::Context> = None;
    let mut current = Frame::empty();
    let mut previous = Frame::empty();
    let mut have_previous = false;
    let mut ended = false;
    let mut packet = ffmpeg::Packet::empty();
    while !picker.done() {
        if !ended {
            match packet.read(&mut input) {
                Ok(()) => {
                    if packet.stream() != stream_index {
                        continue;
                    }
                    match decoder.send_packet(&packet) {
                        Ok(()) => {}
                        // A damaged packet: the decoder may resync on the next key frame;
                        // a frame that never comes is named by the picker.
                        Err(ffmpeg::Error::InvalidData) => continue,
                        Err(e) => return Err(undecodable(e.to_string())),
                    }
                }
                Err(ffmpeg::Error::Eof) => {
                    ended = true;
                    let _ = decoder.send_eof();
                }
                Err(ffmpeg::Error::InvalidData) => continue,
                Err(e) => return Err(undecodable(format!("reading the file: {e}"))),
            }
        }
        let mut got_any = false;
        loop {
            match decoder.receive_frame(&mut current) {
                Ok(()) => {}
                Err(ffmpeg::Error::Other {
                    errno: ffmpeg::error::EAGAIN,
                })
                | Err(ffmpeg::Error::Eof) => break,
                Err(e) => return Err(undecodable(e.to_string())),
            }
            got_any = true;
            stats.decoded += 1;
            let Some(pts) = current.pts().or(current.timestamp()) else {
                continue;
            };
            let t = seconds(pts);
            let prev_t = have_previous
                .then(|| previous.pts().or(previous.timestamp()).map(seconds))
                .flatten();
            // Every wanted time at or before `t` is decided now: its nearest frame is this
            // one or the previous.
            while let Some(w) = picker.next_wanted() {
                if t < w {
                    break;
                }
                let use_previous = prev_t.is_some_and(|p| (w - p) <= (t - w));
                let (frame, ft) = if use_previous {
                    (&previous, prev_t.unwrap_or(t))
                } else {
                    (&current, t)
                };
                picker.check(w, ft)?;
                let rgb = to_rgb(frame, &mut scaler).map_err(|e| undecodable(e.to_string()))?;
                stats.converted += 1;
                picker.take(rgb);
            }
            if picker.done() {
                break;
            }
            std::mem::swap(&mut current, &mut previous);
            have_previous = true;
        }
        if ended && !got_any {
            // Drained: what is still wanted lies past the last frame.
            let last = have_previous
                .then(|| previous.pts().or(previous.timestamp()).map(seconds))
                .flatten();
            while let Some(w) = picker.next_wanted() {
                match last {
                    Some(lt) if (w - lt).abs() < tolerance_s => {
                        let rgb = to_rgb(&previous, &mut scaler)
                            .map_err(|e| undecodable(e.to_string()))?;
                        stats.converted += 1;
                        picker.take(rgb);
                    }
                    _ => {
                        return Err(VideoError::TooShort {
                            path: path.to_path_buf(),
                            wanted: w,
                            last: last.unwrap_or(f64::NAN),
                        })
                    }
                }
            }
        }
    }
    Ok(stats)
}

/// The wanted times still to be given a frame, and where the frames go.
struct Picker<'a> {
    path: &'a Path,
    wanted: &'a [f64],
    tolerance_s: f64,
    given: usize,
    stopped: bool,
    on_frame: &'a mut dyn FnMut(RgbImage) -> bool,
}

impl<'a> Picker<'a> {
    fn new(
        path: &'a Path,
        wanted: &'a [f64],
        tolerance_s: f64,
        on_frame: &'a mut dyn FnMut(RgbImage) -> bool,
    ) -> Self {
        Picker {
            path,
            wanted,
            tolerance_s,
            given: 0,
            stopped: false,
            on_frame,
        }
    }

    fn done(&self) -> bool {
        self.stopped || self.given == self.wanted.len()
    }

    fn next_wanted(&self) -> Option<f64> {
        if self.stopped {
            return None;
        }
        self.wanted.get(self.given).copied()
    }

    fn check(&self, wanted: f64, nearest: f64) -> Result<(), VideoError> {
        if (wanted - nearest).abs() < self.tolerance_s {
            Ok(())
        } else {
            Err(VideoError::NoFrameNear {
                path: self.path.to_path_buf(),
                wanted,
                nearest,
                tolerance_s: self.tolerance_s,
            })
        }
    }

    fn take(&mut self, img: RgbImage) {
        self.given += 1;
        if !(self.on_frame)(img) {
            self.stopped = true;
        }
    }
}

/// Converts a decoded frame to packed RGB24 at its own size (libswscale, bilinear).
fn to_rgb(frame: &Frame, scaler: &mut Option<scaling::Context>) -> Result<RgbImage, ffmpeg::Error> {
    let (w, h, fmt) = (frame.width(), frame.height(), frame.format());
    let fits = scaler.as_ref().is_some_and(|s| {
        let i = s.input();
        i.width == w && i.height == h && i.format == fmt
    });
    if !fits {
        *scaler = Some(scaling::Context::get(
            fmt,
            w,
            h,
            Pixel::RGB24,
            w,
            h,
            scaling::Flags::BILINEAR,
        )?);
    }
    let mut rgb = Frame::empty();
    if let Some(s) = scaler.as_mut() {
        s.run(frame, &mut rgb)?;
    }
    let stride = rgb.stride(0);
    let data = rgb.data(0);
    let row = 3 * w as usize;
    let mut packed = Vec::with_capacity(row * h as usize);
    for y in 0..h as usize {
        packed.extend_from_slice(&data[y * stride..y * stride + row]);
    }
    RgbImage::from_raw(w, h, packed).ok_or(ffmpeg::Error::InvalidData)
}

/// Decodes every frame of the video at `path` without converting any: how many there are
/// (for `urvc-bench import`, which times it).
pub fn decode_all(path: &Path, threads: usize) -> Result<usize, VideoError> {
    let Opened {
        mut input,
        stream_index,
        codec,
        mut decoder,
        ..
    } = Opened::open(path, threads)?;
    let undecodable = |reason: String| VideoError::Undecodable {
        path: path.to_path_buf(),
        codec: codec.clone(),
        reason,
    };
    let mut frame = Frame::empty();
    let mut n = 0;
    let mut packet = ffmpeg::Packet::empty();
    loop {
        let eof = match packet.read(&mut input) {
            Ok(()) if packet.stream() == stream_index => {
                decoder
                    .send_packet(&packet)
                    .map_err(|e| undecodable(e.to_string()))?;
                false
            }
            Ok(()) => continue,
            Err(ffmpeg::Error::Eof) => {
                let _ = decoder.send_eof();
                true
            }
            Err(e) => return Err(undecodable(e.to_string())),
        };
        while decoder.receive_frame(&mut frame).is_ok() {
            n += 1;
        }
        if eof {
            return Ok(n);
        }
    }
}
