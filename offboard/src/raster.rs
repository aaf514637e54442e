//! A small RGB8 raster with the drawing the renders need (lines, dots, triangles, boxes, a
//! built-in 3×5 bitmap font: digits, capitals (lower case drawn as capitals) and `. / = - :`),
//! PNG encode / decode and JPEG decode (keyframes).
//!
//! Everything is integer or plain `f64` arithmetic in a fixed order, so the same calls give
//! the same bytes on every machine.

use std::io::Cursor;

/// Errors of PNG encoding and decoding.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The PNG encoder failed.
    #[error("PNG encoding failed: {0}")]
    Encode(#[from] png::EncodingError),
    /// The bytes are not a PNG this module reads.
    #[error("PNG decoding failed: {0}")]
    Decode(#[from] png::DecodingError),
    /// A PNG that is not 8-bit RGB or RGBA.
    #[error("unsupported PNG layout {color:?} / {depth:?} (8-bit RGB or RGBA only)")]
    Unsupported {
        /// Its colour type.
        color: png::ColorType,
        /// Its bit depth.
        depth: png::BitDepth,
    },
    /// The bytes are not a JPEG this module reads, or it is larger than allowed.
    #[error("JPEG decoding failed: {0}")]
    Jpeg(String),
    /// Pixel data whose length does not match `width · height · 3`.
    #[error("RGB8 data of {len} bytes does not fit {width}×{height}")]
    BadSize {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Length of the data, bytes.
        len: usize,
    },
}

/// An RGB8 image, rows top to bottom, 3 bytes per pixel.
#[derive(Clone, PartialEq, Eq)]
pub struct Image {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl std::fmt::Debug for Image {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Image")
            .field("width", &self.width)
            .field("height", &self.height)
            .finish_non_exhaustive()
    }
}

impl Image {
    /// A `width × height` image filled with `color`.
    pub fn new(width: u32, height: u32, color: [u8; 3]) -> Self {
        let n = width as usize * height as usize;
        let mut data = Vec::with_capacity(n * 3);
        for _ in 0..n {
            data.extend_from_slice(&color);
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// An image from RGB8 rows (top to bottom).
    pub fn from_rgb8(width: u32, height: u32, data: Vec<u8>) -> Result<Self, Error> {
        if data.len() != width as usize * height as usize * 3 {
            return Err(Error::BadSize {
                width,
                height,
                len: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Width, pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height, pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The RGB8 bytes, rows top to bottom.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// The RGB8 bytes, mutably.
    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    fn offset(&self, x: i64, y: i64) -> Option<usize> {
        (x >= 0 && y >= 0 && x < i64::from(self.width) && y < i64::from(self.height))
            .then(|| (y as usize * self.width as usize + x as usize) * 3)
    }

    /// The pixel at `(x, y)`, if inside.
    pub fn get(&self, x: i64, y: i64) -> Option<[u8; 3]> {
        self.offset(x, y)
            .map(|o| [self.data[o], self.data[o + 1], self.data[o + 2]])
    }

    /// Sets the pixel at `(x, y)`; outside is ignored.
    pub fn put(&mut self, x: i64, y: i64, color: [u8; 3]) {
        if let Some(o) = self.offset(x, y) {
            self.data[o..o + 3].copy_from_slice(&color);
        }
    }

    /// Mixes `color` into the pixel at `(x, y)` with opacity `alpha` (0..=255).
    pub fn blend(&mut self, x: i64, y: i64, color: [u8; 3], alpha: u8) {
        if let Some(o) = self.offset(x, y) {
            let a = u32::from(alpha);
            for (c, &n) in self.data[o..o + 3].iter_mut().zip(&color) {
                *c = ((u32::from(*c) * (255 - a) + u32::from(n) * a + 127) / 255) as u8;
            }
        }
    }

    /// Fills the rectangle `[x0, x1) × [y0, y1)` (clipped).
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, color: [u8; 3], alpha: u8) {
        for y in y0.max(0)..y1.min(i64::from(self.height)) {
            for x in x0.max(0)..x1.min(i64::from(self.width)) {
                self.blend(x, y, color, alpha);
            }
        }
    }

    /// A straight line from `a` to `b` (pixel coordinates, centres at integer + 0.5) of the
    /// given width, drawn as a row of filled discs.
    pub fn line(&mut self, a: [f64; 2], b: [f64; 2], width_px: f64, color: [u8; 3]) {
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            self.disc(p, width_px / 2.0, color);
        }
    }

    /// A filled disc of `radius_px` around `c`: every pixel whose centre lies within it.
    pub fn disc(&mut self, c: [f64; 2], radius_px: f64, color: [u8; 3]) {
        let r = radius_px.max(0.5);
        let (x0, x1) = ((c[0] - r).floor() as i64, (c[0] + r).ceil() as i64);
        let (y0, y1) = ((c[1] - r).floor() as i64, (c[1] + r).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let dx = x as f64 + 0.5 - c[0];
                let dy = y as f64 + 0.5 - c[1];
                if dx * dx + dy * dy <= r * r {
                    self.put(x, y, color);
                }
            }
        }
    }

    /// A filled triangle: every pixel whose centre lies inside (or on an edge).
    pub fn triangle(&mut self, v: [[f64; 2]; 3], color: [u8; 3]) {
        let edge = |a: [f64; 2], b: [f64; 2], p: [f64; 2]| {
            (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
        };
        let area = edge(v[0], v[1], v[2]);
        if area == 0.0 {
            return;
        }
        let xs = v.map(|p| p[0]);
        let ys = v.map(|p| p[1]);
        let x0 = xs.iter().copied().fold(f64::INFINITY, f64::min).floor() as i64;
        let x1 = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max).ceil() as i64;
        let y0 = ys.iter().copied().fold(f64::INFINITY, f64::min).floor() as i64;
        let y1 = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max).ceil() as i64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = [x as f64 + 0.5, y as f64 + 0.5];
                let w = [
                    edge(v[1], v[2], p),
                    edge(v[2], v[0], p),
                    edge(v[0], v[1], p),
                ];
                if w.iter().all(|&e| e * area >= 0.0) {
                    self.put(x, y, color);
                }
            }
        }
    }

    /// Draws `text` with the built-in font, top-left corner at `(x, y)`, each font pixel a
    /// `scale × scale` square. Characters the font lacks are drawn as a box.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, color: [u8; 3]) {
        let mut cx = x;
        for ch in text.chars() {
            let glyph = glyph(ch);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                        let px = cx + col as i64 * scale;
                        let py = y + row as i64 * scale;
                        self.fill_rect(px, py, px + scale, py + scale, color, 255);
                    }
                }
            }
            cx += (GLYPH_W as i64 + 1) * scale;
        }
    }

    /// Draws `text` on a filled box with a one-font-pixel padding (a readable label on any
    /// background).
    pub fn label(&mut self, x: i64, y: i64, text: &str, scale: i64, fg: [u8; 3], bg: [u8; 3]) {
        let (w, h) = text_size(text, scale);
        self.fill_rect(x - scale, y - scale, x + w + scale, y + h + scale, bg, 255);
        self.text(x, y, text, scale, fg);
    }

    /// Encodes the image as an 8-bit RGB PNG (deterministic bytes; the fast deflate mode,
    /// since images are encoded on every reasoning step).
    pub fn to_png(&self) -> Result<Vec<u8>, Error> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_compression(png::Compression::Fast);
            let mut writer = enc.write_header()?;
            writer.write_image_data(&self.data)?;
            writer.finish()?;
        }
        Ok(out)
    }

    /// Decodes an 8-bit RGB or RGBA PNG (alpha dropped).
    pub fn from_png(bytes: &[u8]) -> Result<Self, Error> {
        let decoder = png::Decoder::new(Cursor::new(bytes));
        let mut reader = decoder.read_info()?;
        let size = reader
            .output_buffer_size()
            .ok_or(png::DecodingError::LimitsExceeded)?;
        let mut buf = vec![0; size];
        let info = reader.next_frame(&mut buf)?;
        buf.truncate(info.buffer_size());
        let data = match (info.color_type, info.bit_depth) {
            (png::ColorType::Rgb, png::BitDepth::Eight) => buf,
            (png::ColorType::Rgba, png::BitDepth::Eight) => buf
                .chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect(),
            (color, depth) => return Err(Error::Unsupported { color, depth }),
        };
        Self::from_rgb8(info.width, info.height, data)
    }

    /// Decodes a JPEG (a keyframe's colour image) to RGB8, refusing images wider or higher
    /// than `max_side_px`.
    pub fn from_jpeg(bytes: &[u8], max_side_px: usize) -> Result<Self, Error> {
        use zune_jpeg::JpegDecoder;
        use zune_jpeg::zune_core::bytestream::ZCursor;
        use zune_jpeg::zune_core::colorspace::ColorSpace;
        use zune_jpeg::zune_core::options::DecoderOptions;
        let options = DecoderOptions::default()
            .jpeg_set_out_colorspace(ColorSpace::RGB)
            .set_max_width(max_side_px)
            .set_max_height(max_side_px);
        let mut decoder = JpegDecoder::new_with_options(ZCursor::new(bytes), options);
        let data = decoder
            .decode()
            .map_err(|e| Error::Jpeg(format!("{e:?}")))?;
        let info = decoder
            .info()
            .ok_or_else(|| Error::Jpeg("no image header".to_owned()))?;
        Self::from_rgb8(u32::from(info.width), u32::from(info.height), data)
    }

    /// Mean absolute difference per channel between two images of the same size (0..=255);
    /// `None` if the sizes differ. For golden-image tests with a tolerance.
    pub fn mean_abs_diff(&self, other: &Self) -> Option<f64> {
        if (self.width, self.height) != (other.width, other.height) {
            return None;
        }
        if self.data.is_empty() {
            return Some(0.0);
        }
        let sum: u64 = self
            .data
            .iter()
            .zip(&other.data)
            .map(|(&a, &b)| u64::from(a.abs_diff(b)))
            .sum();
        Some(sum as f64 / self.data.len() as f64)
    }
}

const GLYPH_W: usize = 3;

/// Size in pixels of `text` drawn at `scale`.
pub fn text_size(text: &str, scale: i64) -> (i64, i64) {
    let n = text.chars().count() as i64;
    let w = if n == 0 {
        0
    } else {
        (n * (GLYPH_W as i64 + 1) - 1) * scale
    };
    (w, 5 * scale)
}

/// 3×5 glyphs, one row per byte (bit 2 = left column).
fn glyph(ch: char) -> [u8; 5] {
    match ch.to_ascii_uppercase() {
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b011, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        'B' => [0b110, 0b101, 0b110, 0b101, 0b110],
        'E' => [0b111, 0b100, 0b110, 0b100, 0b111],
        'V' => [0b101, 0b101, 0b101, 0b101, 0b010],
        'U' => [0b101, 0b101, 0b101, 0b101, 0b111],
        'I' => [0b111, 0b010, 0b010, 0b010, 0b111],
        'W' => [0b101, 0b101, 0b101, 0b111, 0b101],
        'A' => [0b010, 0b101, 0b111, 0b101, 0b101],
        'C' => [0b011, 0b100, 0b100, 0b100, 0b011],
        'D' => [0b110, 0b101, 0b101, 0b101, 0b110],
        'F' => [0b111, 0b100, 0b110, 0b100, 0b100],
        'G' => [0b011, 0b100, 0b101, 0b101, 0b011],
        'H' => [0b101, 0b101, 0b111, 0b101, 0b101],
        'J' => [0b001, 0b001, 0b001, 0b101, 0b010],
        'K' => [0b101, 0b101, 0b110, 0b101, 0b101],
        'L' => [0b100, 0b100, 0b100, 0b100, 0b111],
        'M' => [0b101, 0b111, 0b111, 0b101, 0b101],
        'N' => [0b110, 0b101, 0b101, 0b101, 0b101],
        'O' => [0b010, 0b101, 0b101, 0b101, 0b010],
        'P' => [0b110, 0b101, 0b110, 0b100, 0b100],
        'Q' => [0b010, 0b101, 0b101, 0b110, 0b011],
        'R' => [0b110, 0b101, 0b110, 0b101, 0b101],
        'S' => [0b011, 0b100, 0b010, 0b001, 0b110],
        'T' => [0b111, 0b010, 0b010, 0b010, 0b010],
        'X' => [0b101, 0b101, 0b010, 0b101, 0b101],
        'Y' => [0b101, 0b101, 0b010, 0b010, 0b010],
        'Z' => [0b111, 0b001, 0b010, 0b100, 0b111],
        '.' => [0, 0, 0, 0, 0b010],
        '/' => [0b001, 0b001, 0b010, 0b100, 0b100],
        '=' => [0, 0b111, 0, 0b111, 0],
        ' ' => [0; 5],
        '-' => [0, 0, 0b111, 0, 0],
        ':' => [0, 0b010, 0, 0b010, 0],
        // '0', and the box drawn for characters the font lacks.
        _ => [0b111, 0b101, 0b101, 0b101, 0b111],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips_and_is_deterministic() {
        let mut img = Image::new(17, 9, [10, 20, 30]);
        img.line([1.0, 1.0], [15.0, 8.0], 1.5, [255, 255, 0]);
        img.text(2, 2, "1000", 1, [255, 0, 0]);
        let a = img.to_png().unwrap();
        let b = img.to_png().unwrap();
        assert_eq!(a, b);
        let back = Image::from_png(&a).unwrap();
        assert_eq!(back, img);
        assert_eq!(img.mean_abs_diff(&back), Some(0.0));
    }

    #[test]
    fn letters_are_distinct_glyphs_and_lower_case_is_upper() {
        let letters = "ABCDEFGHIJKLMNOPQRSTUVWXYZ";
        let glyphs: Vec<_> = letters.chars().map(glyph).collect();
        for i in 0..glyphs.len() {
            for j in i + 1..glyphs.len() {
                assert_ne!(glyphs[i], glyphs[j], "{i} and {j} look the same");
            }
            // none is the box drawn for a missing character ('0')
            assert_ne!(glyphs[i], glyph('0'), "{} is missing", &letters[i..=i]);
        }
        assert_eq!(glyph('g'), glyph('G'));
    }

    #[test]
    fn digits_are_distinct_glyphs() {
        let glyphs: Vec<_> = "0123456789".chars().map(glyph).collect();
        for i in 0..glyphs.len() {
            for j in i + 1..glyphs.len() {
                assert_ne!(glyphs[i], glyphs[j], "{i} and {j} look the same");
            }
        }
        let mut img = Image::new(20, 7, [0; 3]);
        img.text(1, 1, "7", 1, [255; 3]);
        // Top row of a 7 is full, its foot is the middle column only.
        assert_eq!(img.get(1, 1), Some([255; 3]));
        assert_eq!(img.get(3, 1), Some([255; 3]));
        assert_eq!(img.get(1, 5), Some([0; 3]));
        assert_eq!(img.get(2, 5), Some([255; 3]));
    }

    #[test]
    fn triangle_and_disc_cover_their_centres_only() {
        let mut img = Image::new(10, 10, [0; 3]);
        img.triangle([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], [9; 3]);
        assert_eq!(img.get(1, 1), Some([9; 3]));
        assert_eq!(img.get(8, 8), Some([0; 3]));
        img.disc([5.0, 5.0], 1.0, [7; 3]);
        assert_eq!(img.get(5, 5), Some([7; 3]));
        assert_eq!(img.get(7, 5), Some([0; 3]));
    }

    #[test]
    fn jpeg_keyframes_decode_to_rgb() {
        let bytes = include_bytes!("../tests/fixtures/split_32x16.jpg");
        let img = Image::from_jpeg(bytes, 4096).unwrap();
        assert_eq!((img.width(), img.height()), (32, 16));
        let close = |a: [u8; 3], b: [u8; 3]| (0..3).all(|k| a[k].abs_diff(b[k]) < 12);
        assert!(
            close(img.get(4, 8).unwrap(), [220, 30, 30]),
            "{:?}",
            img.get(4, 8)
        );
        assert!(
            close(img.get(28, 8).unwrap(), [30, 30, 220]),
            "{:?}",
            img.get(28, 8)
        );
        assert!(matches!(Image::from_jpeg(bytes, 16), Err(Error::Jpeg(_))));
        assert!(matches!(
            Image::from_jpeg(&bytes[..100], 4096),
            Err(Error::Jpeg(_))
        ));
        assert!(matches!(
            Image::from_jpeg(b"nope", 4096),
            Err(Error::Jpeg(_))
        ));
    }

    #[test]
    fn bad_sizes_are_refused() {
        assert!(matches!(
            Image::from_rgb8(2, 2, vec![0; 11]),
            Err(Error::BadSize { .. })
        ));
        assert!(Image::from_png(b"not a png").is_err());
        assert_eq!(
            Image::new(2, 2, [0; 3]).mean_abs_diff(&Image::new(2, 3, [0; 3])),
            None
        );
    }
}
