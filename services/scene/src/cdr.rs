//! A writer of ROS 2's CDR (XCDR1, little endian, the `00 01 00 00` encapsulation): what
//! `rmw` puts on the wire and MCAP's `ros2msg` profile stores. Every primitive is aligned to its
//! own size, counted from the end of the 4-byte header; strings are a u32 length that counts a
//! terminating NUL, the bytes, the NUL; sequences a u32 count and the elements.

/// A CDR message being written.
pub struct Writer {
    buf: Vec<u8>,
}

impl Default for Writer {
    fn default() -> Self {
        Self::new()
    }
}

impl Writer {
    /// An empty message (the encapsulation header only).
    pub fn new() -> Writer {
        Writer {
            buf: vec![0x00, 0x01, 0x00, 0x00],
        }
    }

    fn align(&mut self, n: usize) {
        let at = self.buf.len() - 4;
        let pad = (n - at % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    /// `uint8` / `bool`.
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    /// `bool`.
    pub fn bool(&mut self, v: bool) -> &mut Self {
        self.u8(v as u8)
    }

    /// `uint32`.
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// `int32`.
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// `float64`.
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// `string` (UTF-8, no interior NUL: one is replaced by U+FFFD so the length stays true).
    pub fn string(&mut self, v: &str) -> &mut Self {
        let clean;
        let v = if v.contains('\0') {
            clean = v.replace('\0', "\u{fffd}");
            clean.as_str()
        } else {
            v
        };
        self.u32(v.len() as u32 + 1);
        self.buf.extend_from_slice(v.as_bytes());
        self.buf.push(0);
        self
    }

    /// The count of a sequence; its elements follow.
    pub fn len(&mut self, n: usize) -> &mut Self {
        self.u32(n as u32)
    }

    /// The message's bytes.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_an_independent_cdr_encoder() {
        #[derive(serde::Serialize)]
        struct S {
            a: u8,
            b: f64,
            c: String,
            d: Vec<u32>,
            e: bool,
            f: i32,
        }
        let s = S {
            a: 7,
            b: -1.5,
            c: "L7".into(),
            d: vec![1, 2, 3],
            e: true,
            f: -9,
        };
        let theirs = cdr_encoding::to_vec::<_, byteorder::LittleEndian>(&s).unwrap();
        let mut w = Writer::new();
        w.u8(7)
            .f64(-1.5)
            .string("L7")
            .len(3)
            .u32(1)
            .u32(2)
            .u32(3)
            .bool(true)
            .i32(-9);
        assert_eq!(&w.finish()[4..], &theirs[..]);
    }
}
