//! The few message layouts urvc reads from a recording, decoded by hand: a protobuf walker for
//! `foxglove.CompressedImage`, a little-endian/big-endian CDR reader for the ROS 2 messages,
//! and the JSON forms. Each is a few dozen lines; a general protobuf or CDR library would add
//! code generation or a schema parser for four fixed layouts.

use base64::Engine as _;
use image::RgbImage;

/// What one image message carries, borrowed from the message bytes where possible.
#[derive(Debug)]
pub enum ImagePayload<'a> {
    /// A compressed image (JPEG, PNG, …); `format` as the message states it.
    Compressed { format: String, data: Bytes<'a> },
    /// Raw pixels in rows of `step` bytes.
    Raw(RawImage<'a>),
}

/// Bytes either borrowed from the message or decoded (base64 in JSON) into a buffer.
#[derive(Debug)]
pub enum Bytes<'a> {
    Borrowed(&'a [u8]),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Bytes<'_> {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Bytes::Borrowed(b) => b,
            Bytes::Owned(v) => v,
        }
    }
}

/// A `sensor_msgs/msg/Image`.
#[derive(Debug)]
pub struct RawImage<'a> {
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub step: u32,
    pub data: &'a [u8],
}

/// Why a raw image cannot become RGB.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RawImageError {
    #[error("raw image of {height} rows × step {step} needs {expected} bytes, got {got}")]
    Size {
        height: u32,
        step: u32,
        expected: u64,
        got: usize,
    },
    #[error("raw image step {step} is shorter than a row of {width} {encoding} pixels")]
    Step {
        width: u32,
        step: u32,
        encoding: String,
    },
    #[error("unknown raw image encoding {0:?} (urvc reads rgb8, bgr8, rgba8, bgra8, mono8)")]
    Encoding(String),
    #[error("raw image is empty ({width} × {height})")]
    Empty { width: u32, height: u32 },
}

impl RawImage<'_> {
    /// The pixels as RGB, checking `height · step` matches the data and `step` holds a row.
    pub fn to_rgb(&self) -> Result<RgbImage, RawImageError> {
        let bpp: u32 = match self.encoding.as_str() {
            "rgb8" | "bgr8" => 3,
            "rgba8" | "bgra8" => 4,
            "mono8" | "8UC1" => 1,
            other => return Err(RawImageError::Encoding(other.to_string())),
        };
        if self.width == 0 || self.height == 0 {
            return Err(RawImageError::Empty {
                width: self.width,
                height: self.height,
            });
        }
        let expected = u64::from(self.height) * u64::from(self.step);
        if expected != self.data.len() as u64 {
            return Err(RawImageError::Size {
                height: self.height,
                step: self.step,
                expected,
                got: self.data.len(),
            });
        }
        let row_bytes = u64::from(self.width) * u64::from(bpp);
        if row_bytes > u64::from(self.step) {
            return Err(RawImageError::Step {
                width: self.width,
                step: self.step,
                encoding: self.encoding.clone(),
            });
        }
        let (w, bpp, step) = (self.width as usize, bpp as usize, self.step as usize);
        let mut rgb = Vec::with_capacity(w * self.height as usize * 3);
        for row in self.data.chunks_exact(step) {
            for px in row[..w * bpp].chunks_exact(bpp) {
                match self.encoding.as_str() {
                    "rgb8" | "rgba8" => rgb.extend_from_slice(&px[..3]),
                    "bgr8" | "bgra8" => rgb.extend_from_slice(&[px[2], px[1], px[0]]),
                    _ => rgb.extend_from_slice(&[px[0], px[0], px[0]]),
                }
            }
        }
        RgbImage::from_raw(self.width, self.height, rgb).ok_or(RawImageError::Empty {
            width: self.width,
            height: self.height,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// CDR (ROS 2): a 4-byte encapsulation header, then fields aligned to their size relative to the
// end of that header.

/// A reader over one CDR-encoded message.
struct Cdr<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cdr<'a> {
    fn new(msg: &'a [u8]) -> Result<Self, String> {
        if msg.len() < 4 {
            return Err(format!("CDR message of {} bytes has no header", msg.len()));
        }
        let little = match msg[1] {
            0x00 | 0x02 => false,
            0x01 | 0x03 => true,
            k => return Err(format!("unknown CDR encapsulation kind {k:#04x}")),
        };
        Ok(Cdr {
            buf: &msg[4..],
            pos: 0,
            little,
        })
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                format!(
                    "CDR message ends inside {what} (needs {n} bytes at offset {}, has {})",
                    self.pos,
                    self.buf.len()
                )
            })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn align(&mut self, n: usize) {
        self.pos = self.pos.div_ceil(n) * n;
    }

    fn u32(&mut self, what: &str) -> Result<u32, String> {
        self.align(4);
        let b: [u8; 4] = self
            .take(4, what)?
            .try_into()
            .map_err(|_| format!("{what}: short read"))?;
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    fn u8(&mut self, what: &str) -> Result<u8, String> {
        Ok(self.take(1, what)?[0])
    }

    fn string(&mut self, what: &str) -> Result<String, String> {
        let n = self.u32(what)? as usize;
        let bytes = self.take(n, what)?;
        // The length counts a trailing NUL.
        let bytes = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        String::from_utf8(bytes.to_vec()).map_err(|_| format!("{what} is not UTF-8"))
    }

    fn bytes(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)? as usize;
        self.take(n, what)
    }

    /// `std_msgs/Header`: `builtin_interfaces/Time stamp` (int32 sec, uint32 nanosec), `string frame_id`.
    fn skip_header(&mut self) -> Result<(), String> {
        self.u32("header.stamp.sec")?;
        self.u32("header.stamp.nanosec")?;
        self.string("header.frame_id")?;
        Ok(())
    }

    fn f32s(&mut self, what: &str) -> Result<Vec<f32>, String> {
        let n = self.u32(what)? as usize;
        self.align(4);
        let raw = self.take(n.checked_mul(4).ok_or("length overflow")?, what)?;
        Ok(raw
            .chunks_exact(4)
            .map(|b| {
                let b = [b[0], b[1], b[2], b[3]];
                if self.little {
                    f32::from_le_bytes(b)
                } else {
                    f32::from_be_bytes(b)
                }
            })
            .collect())
    }

    fn f64s(&mut self, what: &str) -> Result<Vec<f32>, String> {
        let n = self.u32(what)? as usize;
        self.align(8);
        let raw = self.take(n.checked_mul(8).ok_or("length overflow")?, what)?;
        Ok(raw
            .chunks_exact(8)
            .map(|b| {
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                (if self.little {
                    f64::from_le_bytes(a)
                } else {
                    f64::from_be_bytes(a)
                }) as f32
            })
            .collect())
    }

    /// `std_msgs/MultiArrayLayout`: `MultiArrayDimension[] dim` (string, uint32, uint32), `uint32 data_offset`.
    fn skip_layout(&mut self) -> Result<(), String> {
        let dims = self.u32("layout.dim")?;
        for _ in 0..dims {
            self.string("layout.dim.label")?;
            self.u32("layout.dim.size")?;
            self.u32("layout.dim.stride")?;
        }
        self.u32("layout.data_offset")?;
        Ok(())
    }
}

/// `sensor_msgs/msg/CompressedImage`: header, `string format`, `uint8[] data`.
pub fn ros2_compressed_image(msg: &[u8]) -> Result<ImagePayload<'_>, String> {
    let mut r = Cdr::new(msg)?;
    r.skip_header()?;
    let format = r.string("format")?;
    let data = r.bytes("data")?;
    Ok(ImagePayload::Compressed {
        format,
        data: Bytes::Borrowed(data),
    })
}

/// `sensor_msgs/msg/Image`: header, height, width, encoding, is_bigendian, step, `uint8[] data`.
pub fn ros2_image(msg: &[u8]) -> Result<ImagePayload<'_>, String> {
    let mut r = Cdr::new(msg)?;
    r.skip_header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    r.u8("is_bigendian")?;
    let step = r.u32("step")?;
    let data = r.bytes("data")?;
    Ok(ImagePayload::Raw(RawImage {
        height,
        width,
        encoding,
        step,
        data,
    }))
}

/// `std_msgs/msg/Float32MultiArray`: layout, `float32[] data`.
pub fn ros2_float32_array(msg: &[u8]) -> Result<Vec<f32>, String> {
    let mut r = Cdr::new(msg)?;
    r.skip_layout()?;
    r.f32s("data")
}

/// `std_msgs/msg/Float64MultiArray`: layout, `float64[] data` (narrowed to f32).
pub fn ros2_float64_array(msg: &[u8]) -> Result<Vec<f32>, String> {
    let mut r = Cdr::new(msg)?;
    r.skip_layout()?;
    r.f64s("data")
}

// ---------------------------------------------------------------------------------------------
// Protobuf: `foxglove.CompressedImage` is `timestamp = 1` (message), `data = 2` (bytes),
// `format = 3` (string), `frame_id = 4` (string). Only fields 2 and 3 matter; the rest are
// skipped by wire type, so a newer schema with more fields still reads.

fn varint(buf: &[u8], pos: &mut usize) -> Result<u64, String> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *buf
            .get(*pos)
            .ok_or("protobuf message ends inside a varint")?;
        *pos += 1;
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err("protobuf varint longer than 10 bytes".into())
}

/// `foxglove.CompressedImage` in protobuf encoding.
pub fn foxglove_protobuf_image(msg: &[u8]) -> Result<ImagePayload<'_>, String> {
    let mut pos = 0;
    let mut data: &[u8] = &[];
    let mut format = String::new();
    while pos < msg.len() {
        let key = varint(msg, &mut pos)?;
        let (field, wire) = (key >> 3, key & 7);
        match wire {
            0 => {
                varint(msg, &mut pos)?;
            }
            1 => pos += 8,
            5 => pos += 4,
            2 => {
                let n = usize::try_from(varint(msg, &mut pos)?)
                    .map_err(|_| "protobuf length overflow")?;
                let end = pos
                    .checked_add(n)
                    .filter(|&e| e <= msg.len())
                    .ok_or_else(|| format!("protobuf field {field} runs past the message end"))?;
                let value = &msg[pos..end];
                pos = end;
                match field {
                    2 => data = value,
                    3 => {
                        format = String::from_utf8(value.to_vec())
                            .map_err(|_| "format is not UTF-8".to_string())?
                    }
                    _ => {}
                }
            }
            w => {
                return Err(format!(
                    "unsupported protobuf wire type {w} (field {field})"
                ))
            }
        }
        if pos > msg.len() {
            return Err("protobuf message ends inside a fixed-size field".into());
        }
    }
    Ok(ImagePayload::Compressed {
        format,
        data: Bytes::Borrowed(data),
    })
}

// ---------------------------------------------------------------------------------------------
// JSON.

/// `foxglove.CompressedImage` in JSON encoding: `data` is base64 (foxglove's JSON form of bytes).
pub fn foxglove_json_image(msg: &[u8]) -> Result<ImagePayload<'static>, String> {
    #[derive(serde::Deserialize)]
    struct Json {
        data: String,
        #[serde(default)]
        format: String,
    }
    let j: Json = serde_json::from_slice(msg).map_err(|e| format!("bad JSON message: {e}"))?;
    let data = base64::engine::general_purpose::STANDARD
        .decode(j.data.trim())
        .map_err(|e| format!("data is not base64: {e}"))?;
    Ok(ImagePayload::Compressed {
        format: j.format,
        data: Bytes::Owned(data),
    })
}

/// A JSON float vector: `{"data": [...]}` (also `"embedding"`), or a bare array.
pub fn json_vector(msg: &[u8]) -> Result<Vec<f32>, String> {
    let v: serde_json::Value =
        serde_json::from_slice(msg).map_err(|e| format!("bad JSON message: {e}"))?;
    let arr = match &v {
        serde_json::Value::Array(a) => a,
        serde_json::Value::Object(o) => match o.get("data").or_else(|| o.get("embedding")) {
            Some(serde_json::Value::Array(a)) => a,
            _ => return Err("no `data` array of numbers".into()),
        },
        _ => return Err("neither an array nor an object with `data`".into()),
    };
    arr.iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_f64()
                .map(|f| f as f32)
                .ok_or_else(|| format!("data[{i}] is not a number"))
        })
        .collect()
}

/// Whether a JSON message looks like a float vector (and not an image that happens to have
/// a `data` field): used to classify JSON topics whose schema name says nothing.
pub fn is_json_vector(msg: &[u8]) -> bool {
    json_vector(msg).is_ok_and(|v| !v.is_empty())
}

/// Decodes a compressed payload (JPEG, PNG; the format is sniffed from the bytes, since
/// recorders are loose about the `format` string) to RGB.
pub fn decode_compressed(data: &[u8]) -> Result<RgbImage, String> {
    if data.is_empty() {
        return Err("the image data is empty".into());
    }
    let img = image::load_from_memory(data).map_err(|e| e.to_string())?;
    Ok(img.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_size_mismatch_is_refused() {
        let data = vec![0u8; 2 * 6 - 1];
        let raw = RawImage {
            height: 2,
            width: 2,
            encoding: "rgb8".into(),
            step: 6,
            data: &data,
        };
        assert!(matches!(raw.to_rgb(), Err(RawImageError::Size { .. })));
    }

    #[test]
    fn unknown_raw_encoding_and_short_step_are_named() {
        let data = vec![0u8; 8];
        let mut raw = RawImage {
            height: 2,
            width: 2,
            encoding: "yuv422".into(),
            step: 4,
            data: &data,
        };
        assert_eq!(raw.to_rgb(), Err(RawImageError::Encoding("yuv422".into())));
        raw.encoding = "rgb8".into(); // 2 pixels × 3 bytes do not fit a step of 4
        assert!(matches!(raw.to_rgb(), Err(RawImageError::Step { .. })));
        raw.encoding = "bgr8".into();
        raw.step = 6;
        let data = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12];
        raw.data = &data;
        assert_eq!(raw.to_rgb().unwrap().get_pixel(1, 1).0, [12, 11, 10]);
    }

    #[test]
    fn protobuf_fields_are_found_past_unknown_ones() {
        // field 1 (message, empty), field 4 "c", field 3 "png", field 2 [1,2,3], field 9 varint.
        let msg = [
            0x0a, 0x00, 0x22, 0x01, b'c', 0x1a, 0x03, b'p', b'n', b'g', 0x12, 0x03, 1, 2, 3, 0x48,
            0x05,
        ];
        match foxglove_protobuf_image(&msg).unwrap() {
            ImagePayload::Compressed { format, data } => {
                assert_eq!(format, "png");
                assert_eq!(&*data, &[1, 2, 3]);
            }
            other => panic!("{other:?}"),
        }
        assert!(foxglove_protobuf_image(&[0x12, 0x05, 1]).is_err());
    }

    #[test]
    fn cdr_strings_and_alignment_follow_the_header() {
        // CDR_LE header; stamp; frame_id "ab" (len 3 incl. NUL); pad to 4; format "png"; data [9].
        let mut m = vec![0, 1, 0, 0];
        m.extend_from_slice(&1i32.to_le_bytes());
        m.extend_from_slice(&2u32.to_le_bytes());
        m.extend_from_slice(&3u32.to_le_bytes());
        m.extend_from_slice(b"ab\0\0");
        m.extend_from_slice(&4u32.to_le_bytes());
        m.extend_from_slice(b"png\0");
        m.extend_from_slice(&1u32.to_le_bytes());
        m.push(9);
        match ros2_compressed_image(&m).unwrap() {
            ImagePayload::Compressed { format, data } => {
                assert_eq!(format, "png");
                assert_eq!(&*data, &[9]);
            }
            other => panic!("{other:?}"),
        }
        assert!(ros2_compressed_image(&m[..m.len() - 1]).is_err());
    }
}
