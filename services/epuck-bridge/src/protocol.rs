//! The e-puck2's two binary protocols, byte for byte (Webots' `e-puck_wifi` and
//! `e-puck_bluetooth` remote controls and its `e-puck2_server` are the references).
//!
//! - **Wi-Fi** (the robot is a TCP server on port 1000): the host sends a 21-byte command packet
//!   (0x80, request flags, settings, left and right speed as i16 LE steps/s, LEDs, RGB, sound);
//!   the robot answers with packets framed by a one-byte header: 0x02 + 104 bytes of sensors
//!   (proximity 8 × u16 LE at 37, motor steps 2 × i16 LE at 79), 0x01 + a 160 × 120 RGB565
//!   image, or 0x03 (empty).
//! - **Advanced sercom** (serial port or Bluetooth RFCOMM): the host sends negative command
//!   letters ended by 0: −'D' + two i16 LE speeds (no answer), −'N' (8 × u16 LE proximity),
//!   −'Q' (2 × i16 LE motor steps). Answers come back in order, without framing.
//!
//! Nothing here panics on any input: the decoder skips what it cannot frame and counts it.

/// Length of a Wi-Fi command packet.
pub const COMMAND_LEN: usize = 21;
/// First byte of a Wi-Fi command packet.
pub const COMMAND_HEADER: u8 = 0x80;
/// Request flag: stream the camera image.
pub const REQUEST_IMAGE: u8 = 0x01;
/// Request flag: send the sensors.
pub const REQUEST_SENSORS: u8 = 0x02;
/// Header of a sensors packet.
pub const SENSORS_HEADER: u8 = 0x02;
/// Bytes after the sensors header.
pub const SENSORS_LEN: usize = 104;
/// Header of an image packet.
pub const IMAGE_HEADER: u8 = 0x01;
/// Bytes after the image header (160 × 120 RGB565).
pub const IMAGE_LEN: usize = 160 * 120 * 2;
/// Header of an empty packet.
pub const EMPTY_HEADER: u8 = 0x03;
/// Offset of the 8 proximity values in a sensors payload.
pub const PROXIMITY_AT: usize = 37;
/// Offset of the 2 motor step counters in a sensors payload.
pub const STEPS_AT: usize = 79;
/// The largest raw proximity the 12-bit ADC gives; a larger value means a misframed packet.
pub const RAW_MAX: u16 = 4095;
/// Motor steps per wheel revolution.
pub const STEPS_PER_REV: f64 = 1000.0;
/// The fastest wheel speed, steps/s (6.28 rad/s).
pub const MAX_STEPS_PER_S: i16 = 1000;

/// What one answer of the robot says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Reading {
    /// Raw proximity ps0..ps7, 0..=4095 (ambient-corrected by the firmware).
    pub proximity: [u16; 8],
    /// Motor step counters [left, right] (they wrap around).
    pub steps: [i16; 2],
}

/// Wheel speed in rad/s of `steps_per_s`.
pub fn rad_per_s(steps_per_s: f64) -> f64 {
    steps_per_s * std::f64::consts::TAU / STEPS_PER_REV
}

/// Wheel speed in steps/s of `rad_s`, unrounded and unclamped.
pub fn steps_per_s_exact(rad_s: f64) -> f64 {
    rad_s * STEPS_PER_REV / std::f64::consts::TAU
}

/// Wheel speed in steps/s (rounded, clamped to ±1000) of `rad_s`.
pub fn steps_per_s(rad_s: f64) -> i16 {
    let s = (rad_s * STEPS_PER_REV / std::f64::consts::TAU).round();
    s.clamp(-(MAX_STEPS_PER_S as f64), MAX_STEPS_PER_S as f64) as i16
}

/// A Wi-Fi command: set the wheel speeds (steps/s) and ask for the sensors.
pub fn wifi_command(left: i16, right: i16) -> [u8; COMMAND_LEN] {
    let mut c = [0u8; COMMAND_LEN];
    c[0] = COMMAND_HEADER;
    c[1] = REQUEST_SENSORS;
    c[3..5].copy_from_slice(&left.to_le_bytes());
    c[5..7].copy_from_slice(&right.to_le_bytes());
    c
}

/// Reads a Wi-Fi command back (the fake robot's side): (request flags, left, right), or None if
/// it is not one.
pub fn parse_wifi_command(c: &[u8]) -> Option<(u8, i16, i16)> {
    if c.len() != COMMAND_LEN || c[0] != COMMAND_HEADER {
        return None;
    }
    Some((
        c[1],
        i16::from_le_bytes([c[3], c[4]]),
        i16::from_le_bytes([c[5], c[6]]),
    ))
}

/// A sensors packet with its header (the fake robot's side).
pub fn wifi_sensors_packet(r: &Reading) -> [u8; 1 + SENSORS_LEN] {
    let mut p = [0u8; 1 + SENSORS_LEN];
    p[0] = SENSORS_HEADER;
    let payload = &mut p[1..];
    for (i, v) in r.proximity.iter().enumerate() {
        payload[PROXIMITY_AT + 2 * i..PROXIMITY_AT + 2 * i + 2].copy_from_slice(&v.to_le_bytes());
    }
    for (i, v) in r.steps.iter().enumerate() {
        payload[STEPS_AT + 2 * i..STEPS_AT + 2 * i + 2].copy_from_slice(&v.to_le_bytes());
    }
    p
}

/// Reads the proximity and steps out of a 104-byte sensors payload; None if a proximity is
/// above [`RAW_MAX`] (a misframed packet).
pub fn parse_sensors_payload(p: &[u8; SENSORS_LEN]) -> Option<Reading> {
    let mut r = Reading::default();
    for (i, v) in r.proximity.iter_mut().enumerate() {
        *v = u16::from_le_bytes([p[PROXIMITY_AT + 2 * i], p[PROXIMITY_AT + 2 * i + 1]]);
    }
    for (i, v) in r.steps.iter_mut().enumerate() {
        *v = i16::from_le_bytes([p[STEPS_AT + 2 * i], p[STEPS_AT + 2 * i + 1]]);
    }
    r.proximity.iter().all(|v| *v <= RAW_MAX).then_some(r)
}

/// What the Wi-Fi decoder found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Packet {
    /// A sensors packet.
    Sensors(Reading),
    /// An image packet (skipped).
    Image,
    /// An empty packet.
    Empty,
}

/// What the decoder skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecodeStats {
    /// Sensors packets decoded.
    pub sensors: u64,
    /// Bytes that started no known packet (skipped one by one until a header).
    pub garbled_bytes: u64,
    /// Sensors packets with an impossible value (> 4095), dropped whole. (The protocol has no
    /// checksum: a misframed window whose values all look possible cannot be told apart. TCP
    /// delivers bytes intact, so misframing takes a firmware fault or garbage holding a header
    /// byte.)
    pub implausible: u64,
    /// Image packets skipped.
    pub images: u64,
}

/// Frames the robot's Wi-Fi byte stream into packets, whatever arrives: bytes may come in any
/// pieces, with garbage between packets.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    /// Image bytes still to skip.
    skip: usize,
    /// What was decoded and skipped so far.
    pub stats: DecodeStats,
}

impl Decoder {
    /// A decoder with nothing buffered.
    pub fn new() -> Decoder {
        Decoder::default()
    }

    /// Adds received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        let mut bytes = bytes;
        // While an image is being skipped and nothing else is buffered, drop its bytes at once.
        if self.skip > 0 && self.buf.is_empty() {
            let n = self.skip.min(bytes.len());
            self.skip -= n;
            bytes = &bytes[n..];
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes buffered but not yet framed.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Forgets everything buffered (a new connection).
    pub fn reset(&mut self) {
        self.buf.clear();
        self.skip = 0;
    }

    /// The next complete packet, if the buffer holds one.
    pub fn next_packet(&mut self) -> Option<Packet> {
        loop {
            if self.skip > 0 {
                let n = self.skip.min(self.buf.len());
                self.buf.drain(..n);
                self.skip -= n;
                if self.skip > 0 {
                    return None;
                }
            }
            let header = *self.buf.first()?;
            match header {
                SENSORS_HEADER => {
                    if self.buf.len() < 1 + SENSORS_LEN {
                        return None;
                    }
                    let mut payload = [0u8; SENSORS_LEN];
                    payload.copy_from_slice(&self.buf[1..1 + SENSORS_LEN]);
                    match parse_sensors_payload(&payload) {
                        Some(r) => {
                            self.buf.drain(..1 + SENSORS_LEN);
                            self.stats.sensors += 1;
                            return Some(Packet::Sensors(r));
                        }
                        None => {
                            // A whole packet with an impossible value: drop all of it, so that
                            // the next packet is framed at its own header.
                            self.stats.implausible += 1;
                            self.buf.drain(..1 + SENSORS_LEN);
                        }
                    }
                }
                IMAGE_HEADER => {
                    self.buf.drain(..1);
                    self.skip = IMAGE_LEN;
                    self.stats.images += 1;
                    // The image is skipped as it arrives; report it once framed.
                    return Some(Packet::Image);
                }
                EMPTY_HEADER => {
                    self.buf.drain(..1);
                    return Some(Packet::Empty);
                }
                _ => {
                    // Skip the whole run of bytes that start no packet in one drain.
                    let run = self
                        .buf
                        .iter()
                        .position(|b| matches!(*b, SENSORS_HEADER | IMAGE_HEADER | EMPTY_HEADER))
                        .unwrap_or(self.buf.len());
                    self.stats.garbled_bytes += run as u64;
                    self.buf.drain(..run);
                }
            }
        }
    }
}

/// −'D': set the wheel speeds.
pub const SERCOM_SET_SPEED: u8 = (-(b'D' as i8)) as u8;
/// −'N': read the 8 proximity sensors.
pub const SERCOM_PROXIMITY: u8 = (-(b'N' as i8)) as u8;
/// −'Q': read the motor step counters.
pub const SERCOM_STEPS: u8 = (-(b'Q' as i8)) as u8;
/// Length of the sercom request [`sercom_request`] builds.
pub const SERCOM_REQUEST_LEN: usize = 8;
/// Length of the answer to it: 8 × u16 proximity, then 2 × i16 steps.
pub const SERCOM_REPLY_LEN: usize = 20;

/// The sercom request of one frame: set the speeds (steps/s), read proximity and steps.
pub fn sercom_request(left: i16, right: i16) -> [u8; SERCOM_REQUEST_LEN] {
    let (l, r) = (left.to_le_bytes(), right.to_le_bytes());
    [
        SERCOM_SET_SPEED,
        l[0],
        l[1],
        r[0],
        r[1],
        SERCOM_PROXIMITY,
        SERCOM_STEPS,
        0,
    ]
}

/// Reads a sercom request back (the fake robot's side): the speeds, or None if it is not one.
pub fn parse_sercom_request(c: &[u8]) -> Option<(i16, i16)> {
    if c.len() != SERCOM_REQUEST_LEN
        || c[0] != SERCOM_SET_SPEED
        || c[5] != SERCOM_PROXIMITY
        || c[6] != SERCOM_STEPS
        || c[7] != 0
    {
        return None;
    }
    Some((
        i16::from_le_bytes([c[1], c[2]]),
        i16::from_le_bytes([c[3], c[4]]),
    ))
}

/// The answer to [`sercom_request`] (the fake robot's side).
pub fn sercom_reply(r: &Reading) -> [u8; SERCOM_REPLY_LEN] {
    let mut p = [0u8; SERCOM_REPLY_LEN];
    for (i, v) in r.proximity.iter().enumerate() {
        p[2 * i..2 * i + 2].copy_from_slice(&v.to_le_bytes());
    }
    for (i, v) in r.steps.iter().enumerate() {
        p[16 + 2 * i..18 + 2 * i].copy_from_slice(&v.to_le_bytes());
    }
    p
}

/// Reads the answer to [`sercom_request`]; None if a proximity is above [`RAW_MAX`].
pub fn parse_sercom_reply(p: &[u8; SERCOM_REPLY_LEN]) -> Option<Reading> {
    let mut r = Reading::default();
    for (i, v) in r.proximity.iter_mut().enumerate() {
        *v = u16::from_le_bytes([p[2 * i], p[2 * i + 1]]);
    }
    for (i, v) in r.steps.iter_mut().enumerate() {
        *v = i16::from_le_bytes([p[16 + 2 * i], p[17 + 2 * i]]);
    }
    r.proximity.iter().all(|v| *v <= RAW_MAX).then_some(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn reading(k: u16) -> Reading {
        Reading {
            proximity: std::array::from_fn(|i| (k * 37 + i as u16 * 500) % 4096),
            steps: [k as i16 * 3, -(k as i16) * 5],
        }
    }

    #[test]
    fn a_wifi_command_is_21_bytes_with_the_speeds_little_endian() {
        let c = wifi_command(-300, 1000);
        assert_eq!(c.len(), 21);
        assert_eq!((c[0], c[1], c[2]), (0x80, 0x02, 0));
        assert_eq!(i16::from_le_bytes([c[3], c[4]]), -300);
        assert_eq!(i16::from_le_bytes([c[5], c[6]]), 1000);
        assert!(c[7..].iter().all(|b| *b == 0));
        assert_eq!(parse_wifi_command(&c), Some((0x02, -300, 1000)));
        assert_eq!(parse_wifi_command(&c[..20]), None);
    }

    #[test]
    fn sensors_round_trip_through_the_wifi_packet_at_the_documented_offsets() {
        let r = reading(7);
        let p = wifi_sensors_packet(&r);
        assert_eq!(p.len(), 105);
        // proximity 0 at payload bytes 37-38, i.e. packet bytes 38-39 (Webots' e-puck2_server)
        assert_eq!(u16::from_le_bytes([p[38], p[39]]), r.proximity[0]);
        let mut d = Decoder::new();
        d.push(&p);
        assert_eq!(d.next_packet(), Some(Packet::Sensors(r)));
        assert_eq!(d.next_packet(), None);
    }

    #[test]
    fn the_decoder_frames_packets_split_anyhow_and_skips_garbage_images_and_nonsense() {
        let (a, b) = (reading(1), reading(2));
        let mut stream = vec![0x55, 0xAA, 0x00];
        stream.extend_from_slice(&wifi_sensors_packet(&a));
        stream.push(EMPTY_HEADER);
        stream.push(IMAGE_HEADER);
        stream.extend(std::iter::repeat_n(0x02, IMAGE_LEN)); // image bytes that look like headers
                                                             // a sensors packet whose proximity is impossible: skipped as a misframe
        let mut bad = wifi_sensors_packet(&a);
        bad[1 + PROXIMITY_AT + 1] = 0xFF;
        stream.extend_from_slice(&bad[..]);
        stream.extend_from_slice(&wifi_sensors_packet(&b));
        let mut d = Decoder::new();
        let mut got = vec![];
        for chunk in stream.chunks(7) {
            d.push(chunk);
            while let Some(p) = d.next_packet() {
                got.push(p);
            }
        }
        assert_eq!(got[0], Packet::Sensors(a));
        assert_eq!(got[1], Packet::Empty);
        assert_eq!(got[2], Packet::Image);
        assert_eq!(*got.last().unwrap(), Packet::Sensors(b));
        assert_eq!(d.stats.images, 1);
        assert_eq!(d.stats.implausible, 1);
        assert!(d.stats.garbled_bytes >= 3);
        // Nothing but a, b and the skipped packets came out.
        assert_eq!(got.len(), 4, "{got:?}");
    }

    #[test]
    fn a_short_packet_waits_for_the_rest() {
        let p = wifi_sensors_packet(&reading(3));
        let mut d = Decoder::new();
        d.push(&p[..60]);
        assert_eq!(d.next_packet(), None);
        assert_eq!(d.pending(), 60);
        d.push(&p[60..]);
        assert_eq!(d.next_packet(), Some(Packet::Sensors(reading(3))));
    }

    #[test]
    fn the_sercom_request_and_reply_are_the_advanced_sercom_bytes() {
        assert_eq!(
            (SERCOM_SET_SPEED, SERCOM_PROXIMITY, SERCOM_STEPS),
            (0xBC, 0xB2, 0xAF)
        );
        let q = sercom_request(200, -200);
        assert_eq!(q, [0xBC, 200, 0, 0x38, 0xFF, 0xB2, 0xAF, 0]);
        assert_eq!(parse_sercom_request(&q), Some((200, -200)));
        let r = reading(9);
        assert_eq!(parse_sercom_reply(&sercom_reply(&r)), Some(r));
        let mut bad = sercom_reply(&r);
        bad[1] = 0x10; // proximity 0 > 4095
        assert_eq!(parse_sercom_reply(&bad), None);
    }

    #[test]
    fn speeds_convert_between_rad_per_s_and_steps_per_s() {
        assert_eq!(steps_per_s(std::f64::consts::TAU), 1000);
        assert_eq!(steps_per_s(100.0), 1000);
        assert_eq!(steps_per_s(-100.0), -1000);
        assert!((rad_per_s(500.0) - std::f64::consts::PI).abs() < 1e-12);
    }

    proptest! {
        #[test]
        fn no_byte_sequence_makes_the_decoder_panic_or_invent_values(
            bytes in proptest::collection::vec(any::<u8>(), 0..2000),
            chunk in 1usize..300,
        ) {
            let mut d = Decoder::new();
            for c in bytes.chunks(chunk) {
                d.push(c);
                while let Some(p) = d.next_packet() {
                    if let Packet::Sensors(r) = p {
                        prop_assert!(r.proximity.iter().all(|v| *v <= RAW_MAX));
                    }
                }
            }
            prop_assert!(d.pending() <= bytes.len());
        }

        #[test]
        fn arbitrary_sercom_and_command_bytes_parse_or_are_refused_without_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..64),
        ) {
            let _ = parse_wifi_command(&bytes);
            let _ = parse_sercom_request(&bytes);
            if bytes.len() >= SERCOM_REPLY_LEN {
                let mut a = [0u8; SERCOM_REPLY_LEN];
                a.copy_from_slice(&bytes[..SERCOM_REPLY_LEN]);
                if let Some(r) = parse_sercom_reply(&a) {
                    prop_assert!(r.proximity.iter().all(|v| *v <= RAW_MAX));
                }
            }
        }
    }
}
