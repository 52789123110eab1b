//! The robot's values by name, for Foxglove: a frame's `value[k]` means what the robot's
//! description says (the e-puck's `value[3]` is IR sensor `ps3`, the SINAR robot's is distance
//! sensor `d3`), and a Foxglove user should not have to know the wire order to plot it.
//!
//! - `/echoloc/robot`: the description (JSON, as recordings and models hold it) and each
//!   value's index, name and unit; sent again every `scene_every`, for clients that connect
//!   later.
//! - `/echoloc/sensors/named`: each sensor frame as a JSON object of `seq`, `stamp_ns` and
//!   `values`, one field per value named as the description names it, in the description's unit
//!   (Plot: `/echoloc/sensors/named.values.d3`). The bytes on `/echoloc/sensors` stay what the recordings
//!   hold; this is a second view of the same frame.

use echoloc_schemas::{Robot, SensorFrame};
use serde_json::{json, Map, Value};

/// The description's topic.
pub const ROBOT_TOPIC: &str = "/echoloc/robot";
/// The named values' topic.
pub const NAMED_TOPIC: &str = "/echoloc/sensors/named";

/// The JSON schema of [`ROBOT_TOPIC`]'s messages.
pub fn robot_schema() -> Vec<u8> {
    json!({
        "title": "echoloc robot description",
        "type": "object",
        "properties": {
            "attribute": {"type": "string", "description": "the sensor topic's robot attribute: name@fingerprint"},
            "values": {"type": "array", "description": "what each value[k] of a sensor frame is"},
            "description": {"type": "object", "description": "the robot description, as recordings and models hold it"}
        }
    })
    .to_string()
    .into_bytes()
}

/// The message of [`ROBOT_TOPIC`].
pub fn robot_message(robot: &Robot) -> Vec<u8> {
    let values: Vec<Value> = robot
        .value_names()
        .iter()
        .enumerate()
        .map(|(k, name)| json!({"index": k, "name": name, "unit": robot.value_unit(k)}))
        .collect();
    let description: Value =
        serde_json::from_str(&robot.to_json()).expect("a description's JSON parses");
    json!({"attribute": robot.attribute(), "values": values, "description": description})
        .to_string()
        .into_bytes()
}

/// The JSON schema of [`NAMED_TOPIC`]'s messages for `robot`: one number per value, its unit
/// as the description.
pub fn named_schema(robot: &Robot) -> Vec<u8> {
    let mut values = Map::new();
    for (k, name) in robot.value_names().iter().enumerate() {
        values.insert(
            name.clone(),
            json!({"type": ["number", "null"], "description": robot.value_unit(k)}),
        );
    }
    json!({
        "title": format!("echoloc sensor frame of robot {}", robot.name),
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "description": "the frame's seq"},
            "stamp_ns": {"type": "integer", "description": "time the frame was sensed, ns (Unix time on hardware: beyond 2^53, so a JavaScript client rounds it to about 256 ns)"},
            "values": {"type": "object", "properties": values}
        }
    })
    .to_string()
    .into_bytes()
}

/// Writes a robot's frames as JSON objects of their values by name. The names are escaped
/// once, here, not per frame.
#[derive(Debug, Clone)]
pub struct Namer {
    robot: Robot,
    /// Each value's name as a JSON string (quoted, escaped: a description's names are any
    /// unique strings), in wire order.
    keys: Vec<String>,
}

impl Namer {
    /// The namer of `robot`'s frames.
    pub fn new(robot: Robot) -> Namer {
        let keys = robot
            .value_names()
            .iter()
            .map(|n| serde_json::to_string(n).expect("a string serialises"))
            .collect();
        Namer { robot, keys }
    }

    /// The robot it names.
    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    /// `frame` as a JSON object of its values by name, into `buf` (cleared first; allocates
    /// only if `buf` must grow); an error (and `buf` empty) when the frame's counts are not
    /// the robot's (a source that breaks its own description; the reservoir service refuses
    /// such a frame, viz only leaves it unnamed).
    pub fn write(&self, frame: &SensorFrame, buf: &mut Vec<u8>) -> Result<(), String> {
        use std::io::Write;
        buf.clear();
        self.robot.check_frame(frame)?;
        let _ = write!(
            buf,
            "{{\"seq\":{},\"stamp_ns\":{},\"values\":{{",
            frame.seq, frame.stamp_ns
        );
        for (k, (key, v)) in self.keys.iter().zip(frame.inputs()).enumerate() {
            if k > 0 {
                buf.push(b',');
            }
            buf.extend_from_slice(key.as_bytes());
            // JSON has no NaN or infinity: such a reading (a faulty sensor) is null.
            if v.is_finite() {
                let _ = write!(buf, ":{v}");
            } else {
                buf.extend_from_slice(b":null");
            }
        }
        buf.extend_from_slice(b"}}");
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sinar_frame_is_named_by_its_description_in_wire_order() {
        let robot = Robot::sinar();
        let ranges: Vec<f32> = (0..17).map(|k| 0.01 * k as f32).collect();
        let frame = SensorFrame::new(7, 70_000_000, &ranges, &[-0.25]);
        let mut buf = Vec::new();
        Namer::new(robot.clone()).write(&frame, &mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["seq"], 7);
        assert_eq!(v["stamp_ns"], 70_000_000u64);
        let values = v["values"].as_object().unwrap();
        assert_eq!(values.len(), 18);
        for (k, name) in robot.value_names().iter().enumerate() {
            assert_eq!(
                values[name].as_f64().unwrap() as f32,
                frame.value[k],
                "{name}"
            );
        }
        assert_eq!(values["d3"].as_f64().unwrap() as f32, 0.03);
        assert_eq!(values["steer"].as_f64().unwrap() as f32, -0.25);
        // The schema names the same fields, with their units.
        let s: Value = serde_json::from_slice(&named_schema(&robot)).unwrap();
        let props = s["properties"]["values"]["properties"].as_object().unwrap();
        assert_eq!(props.len(), 18);
        assert_eq!(props["d16"]["description"], "m");
        assert_eq!(
            props[robot.actuators[0].name.as_str()]["description"],
            robot.actuators[0].unit.as_str()
        );
    }

    #[test]
    fn names_that_need_escaping_still_make_json() {
        let mut robot = Robot::sinar();
        robot.ranges[0].name = "front \"left\"\\".into();
        let mut ranges = [0.5; 17];
        ranges[1] = f32::NAN;
        let frame = SensorFrame::new(1, 2, &ranges, &[0.0]);
        let mut buf = Vec::new();
        Namer::new(robot.clone()).write(&frame, &mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["values"]["front \"left\"\\"], 0.5);
        assert!(v["values"]["d1"].is_null());
    }

    #[test]
    fn a_frame_that_is_not_the_robots_is_left_unnamed() {
        let frame = SensorFrame::new(1, 2, &[0.5; 8], &[0.0, 0.0]);
        let mut buf = vec![1, 2, 3];
        let e = Namer::new(Robot::sinar())
            .write(&frame, &mut buf)
            .unwrap_err();
        assert!(e.contains("robot sinar has 17 and 1"), "{e}");
        assert!(buf.is_empty());
    }

    #[test]
    fn the_description_message_gives_each_index_its_name_and_unit() {
        let robot = Robot::epuck(0.15).unwrap();
        let v: Value = serde_json::from_slice(&robot_message(&robot)).unwrap();
        assert_eq!(v["attribute"], robot.attribute());
        let values = v["values"].as_array().unwrap();
        assert_eq!(values.len(), 10);
        assert_eq!(values[3]["name"], "ps3");
        assert_eq!(values[3]["unit"], "1 = touching");
        assert_eq!(values[8]["name"], "wheel_left");
        assert_eq!(values[8]["unit"], "rad/s");
        let back = Robot::from_json(&v["description"].to_string(), "test").unwrap();
        assert_eq!(back, robot);
    }
}
