//! Image frames of the contract (§1.3): PNG images in `foxglove.CompressedImage` messages on
//! `/ctdg/frames` (observed) and `/ctdg/counterfactual_frames` (generated), named from
//! transitions by their decimal `frame_id`. It owns the message, the PNG decoding into the
//! pixels a model reads and the encoding of the pixels it returns, and the bounded cache that
//! assembles stacks of recent frames; it knows nothing of models or of MCAP records.
//!
//! [`Frame::decode`] refuses, by frame id, a PNG that does not decode or is not of the
//! dataset's size and channel count. A PNG's channels are its colour type's, 8 bits each: grey
//! 1, grey and alpha 2, RGB 3, RGBA 4; a palette gives its colours' RGB, RGBA where it has a
//! transparency chunk; grey of fewer bits is scaled to 8. A transparency chunk on a grey or RGB
//! PNG (one colour keyed transparent) adds no channel: the frame's colours are its values.
//! python_train's `frames.decode_png` reads the same pixels. [`FrameCache`] keeps the last
//! frames, as many as it was made for, so memory stays flat however long the file; past
//! [`DECODED_FRAMES`] of them it keeps their PNGs and the pixels of those used last.
//!
//! ```
//! use ctdg_infer::frames::{self, FrameCache, FrameShape};
//!
//! let shape = FrameShape { channels: 3, height: 2, width: 2 };
//! let png = frames::encode_png(&[0.5; 12], shape); // [C, H, W] in [0, 1]
//! let mut cache = FrameCache::new(shape, 8);
//! cache.insert(7, &png)?;
//! let mut pixels = Vec::new();
//! cache.append_pixels(7, &mut pixels, 0)?; // [C, H, W] floats, 128/255 each
//! assert_eq!(pixels.len(), 12);
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::collections::{HashMap, VecDeque};

use std::io::Cursor;

use png::{BitDepth, ColorType};

use crate::error::{Error, Result};

/// Channel of observed frames.
pub const FRAMES_TOPIC: &str = "/ctdg/frames";
/// Channel of generated frames.
pub const COUNTERFACTUAL_FRAMES_TOPIC: &str = "/ctdg/counterfactual_frames";
/// Schema name of both frame channels.
pub const FRAME_SCHEMA: &str = "foxglove.CompressedImage";
/// The schema data written with a generated frames channel: `foxglove/CompressedImage.proto`
/// and the `google/protobuf/timestamp.proto` it imports, as a `FileDescriptorSet`.
pub const FRAME_DESCRIPTORS: &[u8] = include_bytes!("proto/foxglove.fds");

/// `google.protobuf.Timestamp`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Timestamp {
    #[prost(int64, tag = "1")]
    pub seconds: i64,
    #[prost(int32, tag = "2")]
    pub nanos: i32,
}

/// `foxglove.CompressedImage`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct CompressedImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(bytes = "vec", tag = "2")]
    pub data: Vec<u8>,
    #[prost(string, tag = "3")]
    pub format: String,
    #[prost(string, tag = "4")]
    pub frame_id: String,
}

impl CompressedImage {
    /// The frame id it carries, or an error naming the bad `frame_id`.
    pub fn id(&self) -> Result<u64> {
        frame_id(&self.frame_id)
    }

    /// A PNG frame stamped with `log_time` (nanoseconds).
    pub fn png(id: u64, data: Vec<u8>, log_time: u64) -> CompressedImage {
        let timestamp = Timestamp { seconds: (log_time / 1_000_000_000) as i64, nanos: (log_time % 1_000_000_000) as i32 };
        CompressedImage { timestamp: Some(timestamp), data, format: "png".into(), frame_id: id.to_string() }
    }
}

/// The frame id a `frame_id` spells: ASCII digits alone, as python_train reads it.
pub fn frame_id(text: &str) -> Result<u64> {
    crate::contract::count(text)
        .ok_or_else(|| Error::Data(format!("a frame's `frame_id` is `{text}`, not a decimal frame id")))
}

/// C, H, W of one frame (the contract's `image_shape`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameShape {
    pub channels: usize,
    pub height: usize,
    pub width: usize,
}

impl FrameShape {
    /// Values in one frame, C × H × W.
    pub fn len(&self) -> usize {
        self.channels * self.height * self.width
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One decoded frame: 8-bit pixels in the model's layout, [C, H, W].
#[derive(Debug, Clone, PartialEq)]
pub struct Frame(Vec<u8>);

impl Frame {
    /// Decodes the PNG of frame `id`, refusing one that does not decode or is not `shape`
    /// with 8 bits a channel.
    pub fn decode(id: u64, png: &[u8], shape: FrameShape) -> Result<Frame> {
        let bad = |why: String| Error::Data(format!("frame {id}: {why}"));
        // A PNG of more than twice the shape's pixels is refused from its header, before its
        // pixels are given memory (python_train's frames.decode_png has the same rule).
        let most = 2 * shape.height as u64 * shape.width as u64;
        let (hwc, info) = match decode_png(png, most) {
            Ok(decoded) => decoded,
            Err(PngError::Larger { width, height }) => {
                return Err(bad(format!(
                    "{width}x{height} pixels, more than twice the dataset's image_shape {},{},{}",
                    shape.channels, shape.height, shape.width
                )))
            }
            Err(PngError::Png(e)) => return Err(bad(format!("not a decodable PNG ({e})"))),
        };
        let (w, h) = (info.width as usize, info.height as usize);
        let channels = match (info.color_type, info.bit_depth) {
            (ColorType::Grayscale, BitDepth::Eight) => 1,
            (ColorType::GrayscaleAlpha, BitDepth::Eight) => 2,
            (ColorType::Rgb, BitDepth::Eight) => 3,
            (ColorType::Rgba, BitDepth::Eight) => 4,
            (color, depth) => {
                return Err(bad(format!("{color:?} pixels of {} bits; the contract's frames have 8 bits a channel", depth as u8)))
            }
        };
        if (channels, h, w) != (shape.channels, shape.height, shape.width) {
            return Err(bad(format!(
                "{w}x{h} pixels of {channels} channel(s); the dataset's image_shape is {},{},{}",
                shape.channels, shape.height, shape.width
            )));
        }
        // PNG rows are [H, W, C]; the model reads planes, [C, H, W].
        let mut chw = vec![0u8; hwc.len()];
        for (i, pixel) in hwc.chunks_exact(channels).enumerate() {
            for (c, &v) in pixel.iter().enumerate() {
                chw[c * h * w + i] = v;
            }
        }
        Ok(Frame(chw))
    }
}

/// Why a PNG gave no pixels.
enum PngError {
    Png(png::DecodingError),
    /// Its header declares more than the pixels allowed.
    Larger { width: u32, height: u32 },
}

impl From<png::DecodingError> for PngError {
    fn from(e: png::DecodingError) -> PngError {
        PngError::Png(e)
    }
}

/// The pixels of a PNG, [H, W, C], with its size and colour, by the module's rule: palettes and
/// grey levels of fewer than 8 bits expanded to 8 bits a channel, a palette's transparency
/// chunk to an alpha channel, a grey or RGB PNG's dropped. One of more than `most` pixels is
/// refused from its header.
fn decode_png(png: &[u8], most: u64) -> std::result::Result<(Vec<u8>, png::OutputInfo), PngError> {
    let mut decoder = png::Decoder::new(Cursor::new(png));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info()?;
    let keyed = matches!(reader.info().color_type, ColorType::Grayscale | ColorType::Rgb);
    let (width, height) = (reader.info().width, reader.info().height);
    if u64::from(width) * u64::from(height) > most {
        return Err(PngError::Larger { width, height });
    }
    let size = reader.output_buffer_size().ok_or(png::DecodingError::LimitsExceeded)?;
    let mut pixels = vec![0u8; size];
    let mut info = reader.next_frame(&mut pixels)?;
    pixels.truncate(info.buffer_size());
    let colours = match info.color_type {
        ColorType::GrayscaleAlpha if keyed => Some((1, ColorType::Grayscale)),
        ColorType::Rgba if keyed => Some((3, ColorType::Rgb)),
        _ => None,
    };
    if let (Some((kept, color)), BitDepth::Eight) = (colours, info.bit_depth) {
        pixels = pixels.chunks_exact(kept + 1).flat_map(|pixel| &pixel[..kept]).copied().collect();
        info.color_type = color;
        info.line_size = info.width as usize * kept;
    }
    Ok((pixels, info))
}

/// Encodes a model's frame, [C, H, W] floats in [0, 1], as a PNG of 8 bits a channel: each
/// value clipped to [0, 1] and rounded to the nearest level.
pub fn encode_png(chw: &[f32], shape: FrameShape) -> Vec<u8> {
    assert_eq!(chw.len(), shape.len(), "a frame has C x H x W values");
    let plane = shape.height * shape.width;
    let mut hwc = vec![0u8; chw.len()];
    for (c, values) in chw.chunks_exact(plane).enumerate() {
        for (i, &v) in values.iter().enumerate() {
            hwc[i * shape.channels + c] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    let color = match shape.channels {
        1 => ColorType::Grayscale,
        2 => ColorType::GrayscaleAlpha,
        3 => ColorType::Rgb,
        4 => ColorType::Rgba,
        n => panic!("{n} channels: a PNG has 1 to 4"),
    };
    let mut png = Vec::new();
    let mut encoder = png::Encoder::new(&mut png, shape.width as u32, shape.height as u32);
    encoder.set_color(color);
    encoder.set_depth(BitDepth::Eight);
    // Fast deflate, as an augment writes a frame per counterfactual; a filter chosen per row.
    encoder.set_compression(png::Compression::Fast);
    encoder.set_filter(png::Filter::Adaptive);
    let mut writer = encoder.write_header().expect("encoding into memory does not fail");
    writer.write_image_data(&hwc).expect("encoding into memory does not fail");
    writer.finish().expect("encoding into memory does not fail");
    png
}

/// The last `capacity` frames inserted, by id, in insertion order: what a transition's stack
/// and next frame are assembled from. A frame is written before the first transition that
/// names it (§1.3), and a transition names frames of its recent past, so a bound on their
/// count keeps memory flat on any file; a transition naming a frame older than that is refused.
/// A cache of more than [`DECODED_FRAMES`] frames (a file that writes its frames long before
/// the transitions naming them) keeps every frame as its PNG and the pixels of the last
/// [`DECODED_FRAMES`] used, decoding again a frame whose pixels it let go: a PNG takes a
/// fraction of its pixels' memory.
pub struct FrameCache {
    shape: FrameShape,
    capacity: usize,
    frames: HashMap<u64, Held>,
    /// Every frame held, oldest first.
    order: VecDeque<u64>,
    /// Where PNGs are kept: frames given pixels, least recently first, with the stamp they
    /// were given them under (a frame let go and decoded again is listed twice, its first
    /// entry stale); and how many frames hold pixels.
    decoded: VecDeque<(u64, u64)>,
    with_pixels: usize,
    stamp: u64,
}

/// The most frames a [`FrameCache`] holds as pixels where it keeps their PNGs: 48 MiB of
/// 128 x 128 RGB frames.
pub const DECODED_FRAMES: usize = 1024;

/// A frame in a [`FrameCache`]: its pixels, its PNG, or both.
struct Held {
    pixels: Option<Frame>,
    png: Option<Vec<u8>>,
    /// When its pixels were last decoded, to tell its current entry in `decoded`.
    stamp: u64,
}

impl FrameCache {
    pub fn new(shape: FrameShape, capacity: usize) -> FrameCache {
        assert!(capacity > 0, "a cache holds at least one frame");
        // Reserved as frames come, not all at once: a cache larger than the file's frames costs
        // nothing.
        FrameCache {
            shape,
            capacity,
            frames: HashMap::new(),
            order: VecDeque::new(),
            decoded: VecDeque::new(),
            with_pixels: 0,
            stamp: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The size and channel count of the frames it holds.
    pub fn shape(&self) -> FrameShape {
        self.shape
    }

    /// Whether it keeps frames' PNGs, letting their pixels go (see the type's documentation).
    pub fn keeps_pngs(&self) -> bool {
        self.capacity > DECODED_FRAMES
    }

    /// Decodes frame `id` and keeps it, dropping the oldest frame beyond the capacity. An id
    /// seen before is refused while the cache still holds it.
    pub fn insert(&mut self, id: u64, png: &[u8]) -> Result<()> {
        let frame = Frame::decode(id, png, self.shape)?;
        self.insert_frame(id, frame, png.to_vec())
    }

    /// [`FrameCache::insert`] of a frame decoded already from `png` (by [`Frame::decode`] with
    /// this cache's shape), such as one decoded on another thread; `png` is dropped unless the
    /// cache keeps PNGs.
    pub fn insert_frame(&mut self, id: u64, frame: Frame, png: Vec<u8>) -> Result<()> {
        if self.frames.contains_key(&id) {
            return Err(Error::Data(format!("frame {id} is written twice")));
        }
        if self.order.len() == self.capacity {
            let oldest = self.order.pop_front().expect("a full cache has an oldest frame");
            if self.frames.remove(&oldest).is_some_and(|held| held.pixels.is_some()) {
                self.with_pixels -= 1;
            }
        }
        self.order.push_back(id);
        let png = self.keeps_pngs().then_some(png);
        self.frames.insert(id, Held { pixels: Some(frame), png, stamp: 0 });
        self.with_pixels += 1;
        self.given_pixels(id);
        Ok(())
    }

    /// Notes that frame `id` was given its pixels, and lets the pixels of the least recently
    /// decoded go beyond [`DECODED_FRAMES`] where PNGs are kept.
    fn given_pixels(&mut self, id: u64) {
        if !self.keeps_pngs() {
            return;
        }
        self.stamp += 1;
        self.frames.get_mut(&id).expect("the frame is held").stamp = self.stamp;
        self.decoded.push_back((id, self.stamp));
        while self.with_pixels > DECODED_FRAMES {
            let (old, stamp) = self.decoded.pop_front().expect("frames with pixels are listed");
            if let Some(held) = self.frames.get_mut(&old).filter(|h| h.stamp == stamp && h.pixels.is_some()) {
                held.pixels = None;
                self.with_pixels -= 1;
            }
        }
    }

    /// Appends frame `id`'s values, [C, H, W] in [0, 1], to `out`; `transition` names the
    /// observed transition in the error when the frame is not held.
    pub fn append_pixels(&mut self, id: u64, out: &mut Vec<f32>, transition: u64) -> Result<()> {
        let held = self.frames.get_mut(&id).ok_or_else(|| {
            Error::Data(format!(
                "observed transition {transition} names frame {id}, which is not among the {} frames written last \
                 before it: it was never written, or written too long before (frames come before the transitions \
                 that name them, contract §1.3; a larger frame cache, augment's --frame-cache or frame_cache= in \
                 Python, reaches further back)",
                self.capacity
            ))
        })?;
        if held.pixels.is_none() {
            let png = held.png.as_deref().expect("a frame whose pixels were let go keeps its PNG");
            held.pixels = Some(Frame::decode(id, png, self.shape)?);
            self.with_pixels += 1;
            self.given_pixels(id);
        }
        let frame = self.frames[&id].pixels.as_ref().expect("decoded above, and the newest are kept");
        out.extend(frame.0.iter().map(|&v| f32::from(v) / 255.0));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: FrameShape = FrameShape { channels: 3, height: 4, width: 5 };

    #[test]
    fn png_round_trip_is_exact_on_levels_and_within_half_a_level_otherwise() {
        let levels: Vec<f32> = (0..SHAPE.len()).map(|i| ((i * 37) % 256) as f32 / 255.0).collect();
        let frame = Frame::decode(1, &encode_png(&levels, SHAPE), SHAPE).unwrap();
        let back: Vec<f32> = frame.0.iter().map(|&v| f32::from(v) / 255.0).collect();
        assert_eq!(back, levels);
        let between: Vec<f32> = levels.iter().map(|v| (v + 0.4 / 255.0).min(1.0)).collect();
        let frame = Frame::decode(1, &encode_png(&between, SHAPE), SHAPE).unwrap();
        assert!(frame.0.iter().zip(&levels).all(|(&v, &l)| (f32::from(v) / 255.0 - l).abs() < 0.5 / 255.0 + 1e-6));
        // out-of-range values are clipped, not wrapped
        let frame = Frame::decode(1, &encode_png(&vec![1.7; SHAPE.len()], SHAPE), SHAPE).unwrap();
        assert!(frame.0.iter().all(|&v| v == 255));
    }

    #[test]
    fn planes_are_channels_of_the_png() {
        // channel c of pixel (y, x) holds 100 c + 10 y + x
        let chw: Vec<f32> = (0..3).flat_map(|c| (0..4).flat_map(move |y| (0..5).map(move |x| (100 * c + 10 * y + x) as f32 / 255.0))).collect();
        let png = encode_png(&chw, SHAPE);
        let (hwc, info) = decode_png(&png, u64::MAX).ok().unwrap();
        assert_eq!((info.width, info.height, info.color_type, info.bit_depth), (5, 4, ColorType::Rgb, BitDepth::Eight));
        assert_eq!(hwc[(3 * 5 + 4) * 3..][..3], [34, 134, 234]);
    }

    /// A 2x1 PNG of `color` at `depth` bits, with `palette` and `trns` chunks where given.
    fn png_of(color: ColorType, depth: BitDepth, data: &[u8], palette: Option<&[u8]>, trns: Option<&[u8]>) -> Vec<u8> {
        let mut png = Vec::new();
        let mut encoder = png::Encoder::new(&mut png, 2, 1);
        encoder.set_color(color);
        encoder.set_depth(depth);
        if let Some(palette) = palette {
            encoder.set_palette(palette.to_vec());
        }
        if let Some(trns) = trns {
            encoder.set_trns(trns.to_vec());
        }
        encoder.write_header().unwrap().write_image_data(data).unwrap();
        png
    }

    /// A PNG whose header declares more pixels than the dataset's frames hold is refused from the
    /// header, before its pixels are given memory (100 000 x 100 000 RGB would be 30 GB).
    #[test]
    fn a_png_declaring_more_pixels_than_the_shape_holds_is_refused_from_its_header() {
        let crc32 = |bytes: &[u8]| {
            let mut c = !0u32;
            for &b in bytes {
                c ^= u32::from(b);
                for _ in 0..8 {
                    c = if c & 1 != 0 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
                }
            }
            !c
        };
        let mut png = png_of(ColorType::Rgb, BitDepth::Eight, &[1, 2, 3, 4, 5, 6], None, None);
        // IHDR after the signature: its length, its type (12..16), width and height (16..24), the
        // rest of its data, then the CRC of type and data (29..33).
        png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = crc32(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        let message = Frame::decode(5, &png, FrameShape { channels: 3, height: 64, width: 64 }).unwrap_err().to_string();
        assert!(message.contains("frame 5: 100000x100000 pixels, more than twice the dataset's image_shape 3,64,64"), "{message}");
    }

    /// python_train's test_frames.py holds its reader to the same cases.
    #[test]
    fn every_colour_type_gives_its_colour_channels() {
        let frame = |png: &[u8], channels| Frame::decode(1, png, FrameShape { channels, height: 1, width: 2 });
        let palette = [10, 20, 30, 200, 210, 220];
        // A palette: its colours, as RGB planes; with a transparency chunk, RGBA.
        let indexed = png_of(ColorType::Indexed, BitDepth::Eight, &[1, 0], Some(&palette), None);
        assert_eq!(frame(&indexed, 3).unwrap().0, [200, 10, 210, 20, 220, 30]);
        let transparent = png_of(ColorType::Indexed, BitDepth::Eight, &[1, 0], Some(&palette), Some(&[255, 0]));
        assert_eq!(frame(&transparent, 4).unwrap().0, [200, 10, 210, 20, 220, 30, 0, 255]);
        // A colour keyed transparent on RGB or grey adds no channel.
        let rgb = png_of(ColorType::Rgb, BitDepth::Eight, &[1, 2, 3, 4, 5, 6], None, Some(&[0, 1, 0, 2, 0, 3]));
        assert_eq!(frame(&rgb, 3).unwrap().0, [1, 4, 2, 5, 3, 6]);
        let grey = png_of(ColorType::Grayscale, BitDepth::Eight, &[7, 9], None, Some(&[0, 7]));
        assert_eq!(frame(&grey, 1).unwrap().0, [7, 9]);
        // One bit of grey, and four, are scaled to 8; 16 bits are refused.
        let bit = png_of(ColorType::Grayscale, BitDepth::One, &[0b1000_0000], None, None);
        assert_eq!(frame(&bit, 1).unwrap().0, [255, 0]);
        let four = png_of(ColorType::Grayscale, BitDepth::Four, &[0xF3], None, None);
        assert_eq!(frame(&four, 1).unwrap().0, [255, 51]);
        let deep = png_of(ColorType::Grayscale, BitDepth::Sixteen, &[1, 0, 2, 0], None, None);
        assert!(frame(&deep, 1).unwrap_err().to_string().contains("of 16 bits"));
    }

    #[test]
    fn refusals_name_the_frame() {
        let message = |id, png: &[u8], shape| Frame::decode(id, png, shape).unwrap_err().to_string();
        let png = encode_png(&[0.0; 60], SHAPE);
        let other = FrameShape { channels: 3, height: 4, width: 6 };
        assert!(message(9, &png, other).contains("frame 9: 5x4 pixels of 3 channel(s); the dataset's image_shape is 3,4,6"));
        let grey = FrameShape { channels: 1, ..SHAPE };
        assert!(message(2, &png, grey).contains("frame 2: 5x4 pixels of 3 channel(s)"));
        assert!(message(4, b"\x89PNG\r\n\x1a\nnot really", SHAPE).contains("frame 4: not a decodable PNG"));
    }

    #[test]
    fn the_cache_holds_its_capacity_and_drops_the_oldest() {
        let mut cache = FrameCache::new(SHAPE, 3);
        let png = encode_png(&[0.25; 60], SHAPE);
        for id in [10, 11, 12, 13] {
            cache.insert(id, &png).unwrap();
        }
        assert_eq!(cache.len(), 3);
        let mut out = Vec::new();
        let message = cache.append_pixels(10, &mut out, 5).unwrap_err().to_string();
        assert!(message.contains("observed transition 5 names frame 10, which is not among the 3 frames"), "{message}");
        cache.append_pixels(13, &mut out, 5).unwrap();
        assert_eq!(out.len(), 60);
        assert!(cache.insert(12, &png).unwrap_err().to_string().contains("frame 12 is written twice"));
    }

    /// Past [`DECODED_FRAMES`], pixels are let go and decoded again from the PNG kept, so a
    /// frame long since written reads as it was inserted.
    #[test]
    fn a_large_cache_keeps_pngs_and_decodes_old_frames_again() {
        let n = DECODED_FRAMES as u64 + 500;
        let mut cache = FrameCache::new(SHAPE, 2 * DECODED_FRAMES);
        assert!(cache.keeps_pngs() && !FrameCache::new(SHAPE, DECODED_FRAMES).keeps_pngs());
        let level = |id: u64| (id % 251) as f32 / 255.0;
        for id in 0..n {
            cache.insert(id, &encode_png(&vec![level(id); SHAPE.len()], SHAPE)).unwrap();
        }
        assert_eq!((cache.len(), cache.with_pixels), (n as usize, DECODED_FRAMES));
        assert!(cache.frames[&0].pixels.is_none() && cache.frames[&(n - 1)].pixels.is_some());
        for id in [0, 3, n - 1, 0] {
            let mut out = Vec::new();
            cache.append_pixels(id, &mut out, 7).unwrap();
            assert_eq!(out, vec![level(id); SHAPE.len()], "frame {id}");
            assert!(cache.with_pixels <= DECODED_FRAMES);
        }
        // Frame 0, decoded again last, is among the most recent to keep their pixels.
        assert!(cache.frames[&0].pixels.is_some() && cache.frames[&1].pixels.is_none());
    }

    /// A frame id is ASCII digits, as python_train reads it; zeros in front are digits too.
    #[test]
    fn frame_ids_are_decimal_digits() {
        assert_eq!(frame_id("007").unwrap(), 7);
        assert_eq!(frame_id("18446744073709551615").unwrap(), u64::MAX);
        for bad in ["", "+0", "-1", " 1", "\u{660}", "0x1", "18446744073709551616"] {
            let message = frame_id(bad).unwrap_err().to_string();
            assert!(message.contains(&format!("`frame_id` is `{bad}`, not a decimal frame id")), "{message}");
        }
    }
}
