//! The live view: `viz` under the supervisor, watched by an independent Foxglove WebSocket
//! client (tests/viz_client.py, the `websockets` package); and a busy port refused by name.

mod util;

use echoloc_schemas::recording::{encode_into, read_segments, segments};
use echoloc_schemas::topic;
use std::path::Path;
use std::time::Duration;
use util::*;

const LONG: Duration = Duration::from_secs(180);

fn config(dir: &Path, prefix: &Prefix, model: &Path, out: &Path, port: u16) -> String {
    let p = dir.join("viz.toml");
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "viz"
bin = "viz"
args = ["--port", "{port}", "--scene-every-s", "0.5"]

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}"]

[[service]]
name = "reservoir-locations"
bin = "reservoir"
task = "locations"
model = "{}"

[[service]]
name = "downsampler-10"
bin = "downsampler"
args = ["--d-t", "10"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "5", "--delivery", "live"]
"#,
            prefix.name(),
            out.display(),
            model.display()
        ),
    )
    .unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn foxglove_clients_see_the_topics_as_recorded_the_map_the_robot_and_the_predictions_judged() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("viz");
    let (model, _) = model(dir.path());
    let out = dir.path().join("live.mcap");
    let c = config(dir.path(), &prefix, &model, &out, 0);
    let (st, so, se) = run(pipeline(dir.path(), &["up", &c]), LONG);
    assert!(st.success(), "{so}{se}");
    let port = viz_port(&dir.path().join("run"), LONG);
    let (st, so, se) = viz_client(port, 6, &[], LONG);
    let (down, _, de) = run(pipeline(dir.path(), &["down", &c]), LONG);
    assert!(st.success(), "viz_client.py: {se}");
    assert!(down.success(), "{de}");
    let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap();
    assert_eq!(got["subprotocol"], "foxglove.sdk.v1");
    assert_eq!(got["missing"], serde_json::json!({}), "{got}");
    for t in [
        "/echoloc/sensors",
        "/echoloc/truth",
        "/echoloc/prediction/locations",
    ] {
        let ch = &got["channels"][t];
        assert_eq!(
            (ch["encoding"].as_str(), ch["schemaEncoding"].as_str()),
            (Some("cdr"), Some("ros2msg")),
            "{t}"
        );
    }
    let count = |t: &str| got["counts"][t].as_u64().unwrap_or(0);
    // 6 s of a 15.6 Hz run with 10-frame blocks, the map every 0.5 s.
    assert!(count("/echoloc/sensors") >= 30, "{got}");
    assert!(count("/echoloc/truth") >= 30, "{got}");
    assert!(count("/world/robot") >= 30, "{got}");
    assert!(count("/echoloc/prediction/locations") >= 3, "{got}");
    assert!(count("/world/prediction") >= 3, "{got}");
    assert!(count("/world/scene") >= 2, "{got}");
    // The accuracy after each prediction: fractions, and the scored raw frames only growing.
    assert!(count("/echoloc/accuracy/locations") >= 3, "{got}");
    // Only the task that runs has an accuracy channel; p2 has no moving bodies to draw.
    for t in [
        "/echoloc/accuracy/events",
        "/echoloc/accuracy/rooms",
        "/world/bodies",
        "/echoloc/bodies",
    ] {
        assert!(got["channels"].get(t).is_none(), "{t} advertised: {got}");
    }
    let acc = got["json"]["/echoloc/accuracy/locations"]
        .as_array()
        .unwrap();
    let mut last_scored = 0;
    for a in acc {
        let scored = a["scored"].as_u64().unwrap();
        assert!(scored >= last_scored, "{a}");
        last_scored = scored;
        for k in ["recent", "all"] {
            if let Some(v) = a[k].as_f64() {
                assert!((0.0..=1.0).contains(&v), "{a}");
            }
        }
    }
    assert!(last_scored > 0, "nothing scored: {acc:?}");
    let texts = |t: &str| -> Vec<String> {
        got["texts"][t]
            .as_array()
            .map(|a| a.iter().map(|s| s.as_str().unwrap().to_string()).collect())
            .unwrap_or_default()
    };
    let scene = texts("/world/scene");
    for id in ["world/geoms", "world/points", "world/rooms"] {
        assert!(scene.iter().any(|s| s == id), "{id} not in {scene:?}");
    }
    let judged = texts("/world/prediction");
    assert!(
        judged
            .iter()
            .any(|s| s.starts_with("locations: ")
                && (s.ends_with("(right)") || s.contains("(truth: "))),
        "no judged prediction in {judged:?}"
    );
    // The sensor frames are the bytes the recorder recorded of the same seqs.
    let frames = read_segments(&segments(&out), &topic::sensors())
        .unwrap()
        .messages;
    let mut buf = Vec::new();
    let mut compared = 0;
    for s in got["sensors"].as_array().unwrap() {
        let seq = s["seq"].as_u64().unwrap();
        if let Some(f) = frames.iter().find(|f| f.seq == seq) {
            encode_into(f, &mut buf);
            assert_eq!(s["hex"].as_str().unwrap(), hex(&buf), "seq {seq}");
            compared += 1;
        }
    }
    assert!(compared >= 10, "{compared} frames compared");
}

/// e2-moving live: a Foxglove client sees the 11 moving obstacles on `/world/bodies`, drawn
/// where `/echoloc/bodies` (which it also gets) puts them, and moving; and the run's recording
/// holds the same bodies messages.
#[test]
fn the_moving_obstacles_of_e2_moving_are_drawn_live_where_the_simulator_has_them() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("vizbodies");
    let out = dir.path().join("live.mcap");
    let c = dir.path().join("bodies.toml");
    std::fs::write(
        &c,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "viz"
bin = "viz"
args = ["--port", "0", "--scene-every-s", "0.5"]

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "e2-moving", "--seed", "3", "--delivery", "live"]
"#,
            prefix.name(),
            out.display()
        ),
    )
    .unwrap();
    let c = c.to_str().unwrap();
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let port = viz_port(&dir.path().join("run"), LONG);
    let (st, so, se) = viz_client(port, 5, &[], LONG);
    let (down, _, de) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "viz_client.py: {se}");
    assert!(down.success(), "{de}");
    let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap();
    for (t, schema) in [
        ("/echoloc/bodies", "echoloc_msgs/msg/Bodies"),
        ("/world/bodies", "foxglove_msgs/msg/SceneUpdate"),
    ] {
        assert_eq!(got["channels"][t]["schemaName"], schema, "{t}: {got}");
    }
    let bodies = got["bodies"].as_array().unwrap();
    let drawn = got["drawn"].as_array().unwrap();
    // 5 s of 10 ms iterations; the obstacles drive 5 mm/s, drawn again every 2 mm.
    assert!(bodies.len() >= 100, "{} bodies messages", bodies.len());
    let xy = |b: &serde_json::Value, i: usize| {
        (b["x"][i].as_f64().unwrap(), b["y"][i].as_f64().unwrap())
    };
    for b in bodies {
        assert_eq!(b["x"].as_array().unwrap().len(), 11, "{b}");
        assert!(
            b["present"].as_array().unwrap().iter().all(|p| p == 1),
            "{b}"
        );
    }
    // Each drawing is of 11 cylinders, each exactly where a bodies message put that obstacle
    // (but the drawings sent before the client had its first bodies message).
    let mut positions = std::collections::BTreeSet::new();
    let (mut matched, mut shapes_seen) = (0, 0);
    for d in drawn {
        assert_eq!(d["id"], "world/bodies");
        let shapes = d["shapes"].as_array().unwrap();
        assert_eq!(shapes.len(), 11, "{d}");
        for (i, p) in shapes.iter().enumerate() {
            let at = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
            positions.insert(format!("{i} {at:?}"));
            matched += bodies.iter().any(|b| xy(b, i) == at) as usize;
            shapes_seen += 1;
        }
    }
    assert!(
        shapes_seen > 0 && matched + 2 * 11 >= shapes_seen,
        "{matched} of {shapes_seen} drawn obstacles are where a bodies message put them"
    );
    println!(
        "e2-moving live: {} bodies messages, {} drawings; {matched} of {shapes_seen} drawn obstacles exactly where a bodies message put them",
        bodies.len(),
        drawn.len()
    );
    // The obstacles moved on the map (not one drawing sent again and again).
    assert!(
        positions.len() > 11,
        "{} drawings, all at the same places",
        drawn.len()
    );
    let first = &bodies[0];
    let last = &bodies[bodies.len() - 1];
    let moved = (0..11).any(|i| {
        let ((x0, y0), (x1, y1)) = (xy(first, i), xy(last, i));
        (x1 - x0).hypot(y1 - y0) > 0.01
    });
    assert!(
        moved,
        "no obstacle moved 1 cm in 5 s at 5 mm/s: {first} {last}"
    );
    // The recording holds the run's bodies, one per frame, as the sensor frames.
    let segs = segments(&out);
    let recorded = read_segments(&segs, &topic::bodies()).unwrap().messages;
    let frames = read_segments(&segs, &topic::sensors()).unwrap().messages;
    assert!(!recorded.is_empty());
    // `down` may stop the recorder between a frame and its bodies.
    assert!(recorded.len().abs_diff(frames.len()) <= 1);
    for (b, f) in recorded.iter().zip(&frames) {
        assert_eq!((b.seq, b.stamp_ns, b.count), (f.seq, f.stamp_ns, 11));
    }
}

/// A fleet robot's next stream is in a world without moving bodies: viz clears the obstacles
/// the last stream's world had on the map, rather than leave them on the new one.
#[test]
fn the_last_worlds_moving_obstacles_are_cleared_when_the_next_stream_has_none() {
    let prefix = Prefix::new("vizclear");
    let mut viz = {
        let mut c = std::process::Command::new(bin("viz"));
        c.args(["--port", "0", "--scene-every-s", "0.5", "--robot"])
            .arg(format!("r1={}", prefix.0));
        Proc::spawn(c)
    };
    viz.wait_for("Foxglove: open ws://", LONG);
    let port: u16 = {
        let log = viz.stderr();
        let at = log.find("Foxglove: open ws://").unwrap();
        let addr = log[at..].split_whitespace().nth(2).unwrap();
        addr.rsplit(':')
            .next()
            .unwrap()
            .trim_end_matches(')')
            .parse()
            .unwrap()
    };
    let client = std::thread::spawn(move || viz_client(port, 20, &["--robots", "r1"], LONG));
    // The client connects while the first stream runs (5 s of it).
    let live = |world: &str, frames: &str| {
        let (st, _, se) = run(
            sim(
                &prefix,
                &["--world", world, "--frames", frames, "--delivery", "live"],
            ),
            LONG,
        );
        assert!(st.success(), "{se}");
    };
    live("e2-moving", "500");
    // Its bus let go of, so that the next stream's topics are made afresh.
    viz.wait_for("the robot's stream is gone", LONG);
    live("e2", "200");
    viz.wait_for("drawing the world world=e2 ", LONG);
    let (st, so, se) = client.join().unwrap();
    assert!(st.success(), "viz_client.py: {se}");
    let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap();
    let drawn: Vec<usize> = got["drawn"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["shapes"].as_array().unwrap().len())
        .collect();
    let cleared = drawn.iter().position(|n| *n == 0);
    assert!(
        drawn.first() == Some(&11) && cleared.is_some(),
        "drawings' shapes: {drawn:?}"
    );
    assert!(
        drawn[cleared.unwrap()..].iter().all(|n| *n == 0),
        "e2-moving's obstacles drawn again on e2: {drawn:?}"
    );
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[test]
fn a_busy_port_makes_up_fail_naming_viz_and_the_address() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("vizbusy");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let p = dir.path().join("busy.toml");
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "viz"
bin = "viz"
args = ["--port", "{port}"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "5", "--delivery", "live"]
"#,
            prefix.name()
        ),
    )
    .unwrap();
    let c = p.to_str().unwrap();
    // An earlier run's lines in the logs are not this run's failure.
    let logs = dir.path().join("run/logs");
    std::fs::create_dir_all(&logs).unwrap();
    for svc in ["viz", "sim"] {
        std::fs::write(
            logs.join(format!("{svc}.log")),
            format!("-- pipeline: {svc} started (run 1) --\nan earlier run's {svc} line\n"),
        )
        .unwrap();
    }
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    let _ = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(!st.success(), "{so}{se}");
    let text = format!("{so}{se}");
    assert!(text.contains("viz"), "{text}");
    assert!(text.contains(&format!("127.0.0.1:{port}")), "{text}");
    assert!(!text.contains("an earlier run's"), "{text}");
    drop(taken);
}

/// The field names of a ROS 2 `.msg` definition (the line's last word before a comment).
fn fields(definition: &str) -> Vec<String> {
    definition
        .lines()
        .map(|l| l.split('#').next().unwrap().trim())
        .filter(|l| !l.is_empty() && !l.contains('='))
        .filter_map(|l| l.split_whitespace().nth(1).map(str::to_string))
        .collect()
}

/// Checks a shipped layout against what viz serves for `robot`: every path a topic and field
/// viz serves (`/echoloc/sensors/named.values.<name>` one of its values), every
/// `/echoloc/sensors.value[k]` labelled as the robot names value k; the number of paths. With
/// `fleet`, a fleet viz's layout: every topic is one of those under a robot's id (`/<id>/…`).
fn check_layout(file: &str, robot: &echoloc_schemas::Robot, fleet: &[&str]) -> usize {
    let strip = |topic: &str| -> String {
        if fleet.is_empty() {
            return topic.to_string();
        }
        fleet
            .iter()
            .find_map(|id| topic.strip_prefix(&format!("/{id}")))
            .unwrap_or_else(|| panic!("{file}: {topic} is under no robot's id {fleet:?}"))
            .to_string()
    };
    use echoloc_schemas::{Message, Prediction, SensorFrame, Truth};
    let text = std::fs::read_to_string(root().join(file)).unwrap();
    let layout: serde_json::Value = serde_json::from_str(&text).unwrap();
    let by_id = layout["configById"].as_object().unwrap();
    // Every panel the layout tree names is configured, and the other way round.
    fn leaves(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::String(s) => out.push(s.clone()),
            v => {
                leaves(&v["first"], out);
                leaves(&v["second"], out);
            }
        }
    }
    let mut panels = Vec::new();
    leaves(&layout["layout"], &mut panels);
    let mut ids: Vec<String> = by_id.keys().cloned().collect();
    panels.sort();
    ids.sort();
    assert_eq!(panels, ids, "{file}");
    let named: Vec<String> = robot
        .value_names()
        .iter()
        .map(|n| format!("values.{n}"))
        .collect();
    let schemas = [
        ("/echoloc/sensors", fields(SensorFrame::DEFINITION)),
        ("/echoloc/sensors/named", named),
        ("/echoloc/truth", fields(Truth::DEFINITION)),
        (
            "/echoloc/prediction/locations",
            fields(Prediction::DEFINITION),
        ),
        ("/echoloc/prediction/rooms", fields(Prediction::DEFINITION)),
    ];
    let accuracy: Vec<String> =
        serde_json::from_slice::<serde_json::Value>(&echoloc_viz::accuracy_schema()).unwrap()
            ["properties"]
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect();
    let accuracy_topics: Vec<String> = echoloc_schemas::Task::ALL
        .iter()
        .map(|t| echoloc_viz::accuracy_topic(*t))
        .collect();
    let mut schemas: Vec<(&str, Vec<String>)> = schemas.into_iter().collect();
    for t in &accuracy_topics {
        schemas.push((t.as_str(), accuracy.clone()));
    }
    let mut paths = 0;
    for (id, panel) in by_id {
        for p in panel["paths"].as_array().into_iter().flatten() {
            let value = p["value"].as_str().unwrap();
            let (topic, field) = value.split_once('.').unwrap();
            let topic = strip(topic);
            let topic = topic.as_str();
            // A sensor value's label is the name the robot's description gives it.
            if let Some(k) = field.strip_prefix("value[") {
                let k: usize = k.trim_end_matches(']').parse().unwrap();
                assert_eq!(
                    p["label"].as_str(),
                    robot.value_names().get(k).map(String::as_str),
                    "{file}: {id}: {value}"
                );
            }
            let field = field.split('[').next().unwrap();
            let (_, known) = schemas
                .iter()
                .find(|(t, _)| *t == topic)
                .unwrap_or_else(|| panic!("{file}: {id}: {topic} is not a topic viz serves"));
            assert!(
                known.iter().any(|f| f == field),
                "{file}: {id}: {value}: no field {field} in {known:?}"
            );
            paths += 1;
        }
        for topic in panel["topics"]
            .as_object()
            .into_iter()
            .flat_map(|o| o.keys())
        {
            let topic = strip(topic);
            assert!(
                [
                    echoloc_scene::SCENE_TOPIC,
                    echoloc_scene::ROBOT_TOPIC,
                    echoloc_scene::bodies::BODIES_TOPIC,
                    echoloc_viz::view::PREDICTION_TOPIC
                ]
                .contains(&topic.as_str()),
                "{file}: {id}: {topic}"
            );
        }
    }
    paths
}

#[test]
fn the_foxglove_layouts_show_only_topics_and_fields_viz_serves() {
    use echoloc_schemas::Robot;
    assert_eq!(
        check_layout(
            "deploy/foxglove-layout.json",
            &Robot::epuck(0.15).unwrap(),
            &[]
        ),
        18
    );
    assert_eq!(
        check_layout("deploy/foxglove-layout-sinar.json", &Robot::sinar(), &[]),
        10
    );
    // deploy/fleet.toml's viz: the four robots' maps and accuracies.
    let fleet = ["epuck-1", "epuck-2", "epuck-3", "epuck-4"];
    assert_eq!(
        check_layout(
            "deploy/foxglove-layout-fleet.json",
            &Robot::epuck(0.15).unwrap(),
            &fleet
        ),
        8
    );
}

/// A Foxglove client that subscribes to everything and then reads nothing for 8 s: no gap
/// anywhere on the bus, and viz goes on serving other clients.
#[test]
fn a_client_that_never_reads_slows_nothing_on_the_bus() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("vizstall");
    let (model, _) = model(dir.path());
    let out = dir.path().join("live.mcap");
    let c = config(dir.path(), &prefix, &model, &out, 0);
    let (st, so, se) = run(pipeline(dir.path(), &["up", &c]), LONG);
    assert!(st.success(), "{so}{se}");
    let port = viz_port(&dir.path().join("run"), LONG);
    let before = sent(&prefix, "sim", "echoloc/sensors");
    let (st, so, se) = viz_client(port, 8, &["--stall"], LONG);
    assert!(st.success(), "stalled client: {se}");
    assert!(so.contains("\"subscribed\""), "{so}");
    // Still serving: a reading client gets the stream.
    let (st, so, se) = viz_client(port, 3, &[], LONG);
    assert!(st.success(), "viz_client.py: {se}");
    let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap();
    assert!(
        got["counts"]["/echoloc/sensors"].as_u64().unwrap_or(0) >= 15,
        "{got}"
    );
    // The live simulator kept its pace (15.6 Hz: about 170 frames in 11 s) and no consumer
    // missed a message.
    let during = sent(&prefix, "sim", "echoloc/sensors") - before;
    assert!(during >= 100, "{during} frames in 11 s");
    let p = progress(&prefix, "downsampler-10").unwrap();
    let port = p
        .port(
            echoloc_schemas::progress::Direction::Input,
            "echoloc/sensors",
        )
        .unwrap()
        .clone();
    assert_eq!((port.gaps, port.missing), (0, 0), "downsampler: {port:?}");
    let (st, _, se) = run(pipeline(dir.path(), &["down", &c]), LONG);
    assert!(st.success(), "{se}");
    // The recorder saw no gap on any topic (it writes each into the file).
    for seg in segments(&out) {
        let meta = echoloc_schemas::recording::Recording::open(&seg)
            .unwrap()
            .metadata()
            .unwrap();
        assert!(
            !meta.iter().any(|(n, _)| n == "gap"),
            "{}: {meta:?}",
            seg.display()
        );
    }
}

/// The shipped SINAR config, as a user starts it on a fresh clone (only its prefix and viz port
/// changed): `up` records the paper's 180,000 iterations in e2 and trains the locations model
/// first (fewer would not do: least squares on a third of the blocks needs at least as many
/// of them as the 801 weights it fits), then runs the robot live; a Foxglove client sees its 17 + 1 values,
/// named as its description names them, the predictions and the map; and the run is recorded
/// as the SINAR robot's.
#[test]
fn the_shipped_sinar_config_bootstraps_runs_live_and_names_its_values_in_foxglove() {
    use echoloc_schemas::Robot;
    let dir = tempfile::tempdir().unwrap();
    // The bootstrap records with the checkout's deploy/record, as on a fresh clone.
    std::os::unix::fs::symlink(root().join("deploy"), dir.path().join("deploy")).unwrap();
    let prefix = Prefix::new("sinarup");
    let shipped = std::fs::read_to_string(root().join("deploy/sinar.toml")).unwrap();
    let port = r#"args = ["--port", "8766"]"#;
    assert!(
        shipped.contains(port),
        "deploy/sinar.toml no longer has {port}"
    );
    let config = format!("prefix = \"{}\"\n{shipped}", prefix.name())
        .replace(port, r#"args = ["--port", "0", "--scene-every-s", "0.5"]"#);
    let c = dir.path().join("sinar.toml");
    std::fs::write(&c, config).unwrap();
    let c = c.to_str().unwrap();
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    assert!(
        dir.path()
            .join("models/sinar-e2/locations.safetensors")
            .exists(),
        "{so}"
    );
    let port = viz_port(&dir.path().join("run/sinar"), LONG);
    // Its viz listens on loopback, and nothing else listens at all.
    assert_only_loopback_listeners(&[dir.path().join("run/sinar")]);
    let (st, so, se) = viz_client(port, 6, &[], LONG);
    let (down, _, de) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "viz_client.py: {se}");
    assert!(down.success(), "{de}");
    let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap();
    assert_eq!(got["missing"], serde_json::json!({}), "{got}");
    for t in ["/echoloc/robot", "/echoloc/sensors/named"] {
        let ch = &got["channels"][t];
        assert_eq!(
            (ch["encoding"].as_str(), ch["schemaEncoding"].as_str()),
            (Some("json"), Some("jsonschema")),
            "{t}"
        );
    }
    let count = |t: &str| got["counts"][t].as_u64().unwrap_or(0);
    assert!(count("/echoloc/prediction/locations") >= 1, "{got}");
    assert!(count("/world/scene") >= 1, "{got}");
    // The description: each value's name and unit, SINAR's.
    let robot = Robot::sinar();
    let described = &got["json"]["/echoloc/robot"][0];
    assert_eq!(described["attribute"], robot.attribute(), "{described}");
    let names: Vec<&str> = described["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, robot.value_names());
    // Every frame has 17 ranges and 1 actuator, and its named twin has the same values.
    let sensors = got["sensors"].as_array().unwrap();
    assert!(!sensors.is_empty(), "{got}");
    let named = got["json"]["/echoloc/sensors/named"].as_array().unwrap();
    let mut compared = 0;
    for s in sensors {
        assert_eq!(s["ranges"].as_array().unwrap().len(), 17, "{s}");
        assert_eq!(s["actuators"].as_array().unwrap().len(), 1, "{s}");
        let Some(n) = named.iter().find(|n| n["seq"] == s["seq"]) else {
            continue;
        };
        let values: Vec<f64> = s["ranges"]
            .as_array()
            .unwrap()
            .iter()
            .chain(s["actuators"].as_array().unwrap())
            .map(|v| v.as_f64().unwrap())
            .collect();
        for (name, v) in robot.value_names().iter().zip(values) {
            assert_eq!(
                n["values"][name].as_f64().unwrap() as f32,
                v as f32,
                "seq {}: {name}",
                s["seq"]
            );
        }
        compared += 1;
    }
    assert!(compared >= 1, "no frame had its named twin: {got}");
    // The run is recorded as the SINAR robot's.
    let live: Vec<_> = std::fs::read_dir(dir.path().join("recordings"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("sinar-live-")
        })
        .collect();
    assert!(!live.is_empty(), "no live recording");
    for seg in &live {
        let rec = echoloc_schemas::recording::Recording::open(seg).unwrap();
        assert_eq!(rec.robot().unwrap(), robot, "{}", seg.display());
    }
}

/// The frames a Foxglove client saw on `topic` equal the bytes `recording` holds of the same
/// seqs (at least `min` compared); how many of them the recording had.
fn assert_frames_are_recorded(got: &serde_json::Value, topic: &str, recording: &Path, min: usize) {
    let frames = read_segments(&segments(recording), &topic::sensors())
        .unwrap()
        .messages;
    let mut buf = Vec::new();
    let mut compared = 0;
    for s in got["frames"][topic].as_array().unwrap() {
        let seq = s["seq"].as_u64().unwrap();
        if let Some(f) = frames.iter().find(|f| f.seq == seq) {
            encode_into(f, &mut buf);
            assert_eq!(s["hex"].as_str().unwrap(), hex(&buf), "{topic} seq {seq}");
            compared += 1;
        }
    }
    assert!(compared >= min, "{topic}: {compared} frames compared");
}

#[test]
fn one_viz_shows_every_robot_of_a_fleet_under_its_id_and_outlives_a_robots_restart() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let (model, _) = model(root);
    std::fs::create_dir_all(root.join("fleet")).unwrap();
    // Robot k's run is on prefix <base>k_, the fleet's viz on its own.
    let (base, viz_prefix) = (Prefix::new("vizfleet"), Prefix::new("vizfleetv"));
    let robot_prefixes: Vec<Prefix> = (1..=2)
        .map(|k| Prefix(format!("{}{k}_", base.name())))
        .collect();
    std::fs::write(
        root.join("fleet/robot.toml"),
        format!(
            r#"prefix = "{{base}}{{index}}"
run_dir = "run/{{robot}}"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{{out}}/{{robot}}-{{time}}.mcap"]

[[service]]
name = "reservoir-locations"
bin = "reservoir"
task = "locations"
model = "{model}"

[[service]]
name = "downsampler-10"
bin = "downsampler"
args = ["--d-t", "10"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "{{index}}", "--delivery", "live"]
"#,
            model = model.display()
        ),
    )
    .unwrap();
    std::fs::write(
        root.join("fleet/viz.toml"),
        r#"prefix = "{viz_prefix}"
run_dir = "run/{fleet}/viz"

[[service]]
name = "viz"
bin = "viz"
args = ["--port", "0", "--scene-every-s", "0.5"]
"#,
    )
    .unwrap();
    let fleet = root.join("fleet.toml");
    std::fs::write(
        &fleet,
        format!(
            r#"[fleet]
robots = ["viz-a", "viz-b"]
runs = ["fleet/robot.toml"]
once = ["fleet/viz.toml"]
vars = {{ base = "{}", viz_prefix = "{}", out = "{}" }}
"#,
            base.name(),
            viz_prefix.name(),
            root.display()
        ),
    )
    .unwrap();
    let f = fleet.to_str().unwrap();
    // However the test ends, the fleet's detached supervisors and services stop.
    let _down = DownOnDrop(root, f);
    let (st, so, se) = run(pipeline(root, &["up", f]), LONG);
    assert!(st.success(), "{so}{se}");
    assert!(
        so.contains("(the whole fleet ") && so.contains("3 runs up"),
        "{so}"
    );
    let (st, so, _) = run(pipeline(root, &["status", f, "--sample-s", "0"]), LONG);
    assert!(st.success(), "{so}");
    let shows = format!(
        "viz shows every robot: viz-a (prefix {}), viz-b (prefix {})",
        robot_prefixes[0].name(),
        robot_prefixes[1].name()
    );
    assert!(so.contains(&shows), "{shows}\n{so}");

    let port = viz_port(&root.join("run/fleet/viz"), LONG);
    let (st, so, se) = viz_client(port, 6, &["--robots", "viz-a,viz-b"], LONG);
    assert!(st.success(), "viz_client.py: {se}");
    let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap();
    // Each robot's topics under its id (the client checks every schema), and the layout.
    assert_eq!(got["missing"], serde_json::json!({}), "{got}");
    let count = |t: &str| got["counts"][t].as_u64().unwrap_or(0);
    for id in ["viz-a", "viz-b"] {
        assert!(
            count(&format!("/{id}/echoloc/sensors")) >= 30,
            "{id}: {got}"
        );
        assert!(count(&format!("/{id}/world/robot")) >= 30, "{id}: {got}");
        assert!(
            count(&format!("/{id}/world/prediction")) >= 3,
            "{id}: {got}"
        );
        assert!(
            count(&format!("/{id}/echoloc/accuracy/locations")) >= 3,
            "{id}: {got}"
        );
        // Its robot is labelled with its id; its map and robot are in its own frame.
        let robot = got["texts"][format!("/{id}/world/robot")].to_string();
        assert!(robot.contains(id), "{robot}");
    }
    assert!(
        count("/echoloc/sensors") == 0,
        "no robot under the run's own names: {got}"
    );
    let tf = got["texts"]["/tf"].to_string();
    assert!(
        tf.contains("world") && tf.contains("viz-a") && tf.contains("viz-b"),
        "{tf}"
    );

    // Robot b's run stops: viz lets go of its bus (b's prefix leaves no file) and stays up.
    let (st, so, se) = run(pipeline(root, &["down", f, "--robot", "viz-b"]), LONG);
    assert!(st.success(), "{so}{se}");
    assert!(
        robot_prefixes[1].shm_files().is_empty(),
        "{:?}",
        robot_prefixes[1].shm_files()
    );
    let recording = |id: &str| -> Vec<std::path::PathBuf> {
        let mut v: Vec<_> = std::fs::read_dir(root)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                let n = p.file_name().unwrap().to_string_lossy().into_owned();
                n.starts_with(&format!("{id}-")) && n.ends_with(".mcap")
            })
            .collect();
        v.sort();
        v
    };
    // What Foxglove saw of each robot is what that robot's recorder recorded, not the other's.
    let b_first = recording("viz-b");
    assert_eq!(b_first.len(), 1, "{b_first:?}");
    assert_frames_are_recorded(&got, "/viz-b/echoloc/sensors", &b_first[0], 10);

    // Back up: the same viz shows it again.
    let (st, so, se) = run(pipeline(root, &["up", f, "--robot", "viz-b"]), LONG);
    assert!(st.success(), "{so}{se}");
    let mut again = serde_json::Value::Null;
    wait_until("viz showing robot b again", LONG, || {
        let (st, so, _) = viz_client(port, 2, &["--robots", "viz-a,viz-b"], LONG);
        again = serde_json::from_str(so.trim()).unwrap_or_default();
        st.success()
            && again["counts"]["/viz-b/echoloc/sensors"]
                .as_u64()
                .unwrap_or(0)
                >= 5
    });
    let (st, so, _) = run(pipeline(root, &["status", f, "--sample-s", "0"]), LONG);
    assert!(st.success(), "{so}");
    assert!(
        line_with(&so, "  viz   ").is_some_and(|l| l.contains("healthy")),
        "{so}"
    );

    let (st, so, se) = run(pipeline(root, &["down", f]), LONG);
    assert!(st.success(), "{so}{se}");
    assert_eq!(so.matches(": stopped").count(), 3, "{so}");
    let a = recording("viz-a");
    assert_eq!(a.len(), 1, "{a:?}");
    assert_frames_are_recorded(&got, "/viz-a/echoloc/sensors", &a[0], 10);
    let b = recording("viz-b");
    assert_eq!(b.len(), 2, "{b:?}");
    assert_frames_are_recorded(&again, "/viz-b/echoloc/sensors", &b[1], 3);
    for p in robot_prefixes.iter().chain([&viz_prefix]) {
        assert!(p.shm_files().is_empty(), "{:?}", p.shm_files());
    }
}

#[test]
fn a_robot_given_twice_or_malformed_is_refused_by_name() {
    let p = Prefix::new("vizbad");
    for (args, code, says) in [
        (
            vec!["--robot", "a=x1_", "--robot", "a=x2_"],
            1,
            "--robot a=x1_ and --robot a=x2_: each robot needs its own id and prefix",
        ),
        (
            vec!["--robot", "a=x1_", "--robot", "b=x1_"],
            1,
            "--robot a=x1_ and --robot b=x1_",
        ),
        (vec!["--robot", "a"], 2, "'a': expected ID=IOX_PREFIX"),
        (vec!["--robot", "A=x"], 2, "robot id 'A'"),
    ] {
        let mut cmd = std::process::Command::new(bin("viz"));
        cmd.args(["--iox-prefix", &p.0, "--port", "0", "--duration-s", "5"])
            .args(&args);
        let (st, so, se) = run(cmd, LONG);
        assert_eq!(st.code(), Some(code), "{args:?}: {so}{se}");
        assert!(se.contains(says), "{args:?}: {se}");
        assert!(!se.contains("panicked"), "{se}");
    }
}

#[test]
fn a_fleets_viz_follows_the_fleet_file_and_a_frozen_one_is_named_not_waited_for_forever() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::create_dir_all(root.join("fleet")).unwrap();
    let (base, viz_prefix) = (Prefix::new("vizfol"), Prefix::new("vizfolv"));
    let b_prefix = Prefix(format!("{}2_", base.name()));
    std::fs::write(
        root.join("fleet/robot.toml"),
        r#"prefix = "{base}{index}"
run_dir = "run/{robot}"

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "{index}", "--delivery", "live"]
"#,
    )
    .unwrap();
    std::fs::write(
        root.join("fleet/viz.toml"),
        r#"prefix = "{viz_prefix}"
run_dir = "run/{fleet}/viz"

[[service]]
name = "viz"
bin = "viz"
args = ["--port", "0"]
"#,
    )
    .unwrap();
    let fleet = root.join("fleet.toml");
    let write_fleet = |robots: &str| {
        std::fs::write(
            &fleet,
            format!(
                "[fleet]\nrobots = {robots}\nruns = [\"fleet/robot.toml\"]\nonce = [\"fleet/viz.toml\"]\nvars = {{ base = \"{}\", viz_prefix = \"{}\" }}\n",
                base.name(),
                viz_prefix.name()
            ),
        )
        .unwrap()
    };
    write_fleet("[\"fol-a\"]");
    let f = fleet.to_str().unwrap();
    let _down = DownOnDrop(root, f);
    let (st, so, se) = run(pipeline(root, &["up", f]), LONG);
    assert!(st.success(), "{so}{se}");
    // A robot added to the file: the running viz was given only the first; `up` starts the
    // new robot and gives the viz both.
    write_fleet("[\"fol-a\", \"fol-b\"]");
    let (_, so, _) = run(pipeline(root, &["status", f, "--sample-s", "0"]), LONG);
    assert!(so.contains("the fleet file lists fol-a"), "{so}");
    let (st, so, se) = run(pipeline(root, &["up", f]), LONG);
    assert!(st.success(), "{so}{se}");
    assert!(
        so.contains("its viz shows other robots than the fleet file lists now: restarting it"),
        "{so}"
    );
    let (_, so, _) = run(pipeline(root, &["status", f, "--sample-s", "0"]), LONG);
    assert!(so.contains("viz shows every robot: fol-a (prefix "), "{so}");
    assert!(
        so.contains(&format!("fol-b (prefix {})", b_prefix.name())),
        "{so}"
    );
    let viz_pid = || -> i32 {
        let (_, so, _) = run(
            pipeline(root, &["status", f, "--sample-s", "0", "--json"]),
            LONG,
        );
        let j: serde_json::Value = serde_json::from_str(&so).unwrap();
        let runs = j["runs"].as_array().unwrap();
        runs.last().unwrap()["state"]["services"][0]["pid"]
            .as_i64()
            .unwrap() as i32
    };
    // Wait until the viz holds robot b's bus (it relays its sensors).
    let port = viz_port(&root.join("run/fleet/viz"), LONG);
    wait_until("viz relaying robot b", LONG, || {
        let (st, so, _) = viz_client(port, 1, &["--robots", "fol-a,fol-b"], LONG);
        let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap_or_default();
        st.success()
            && got["counts"]["/fol-b/echoloc/sensors"]
                .as_u64()
                .unwrap_or(0)
                > 0
    });
    // Frozen, the viz cannot let go: `down` of robot b stops it, waits a bounded time, and
    // names the viz as what holds the shared memory.
    let pid = viz_pid();
    send_signal(pid, libc::SIGSTOP);
    let (st, so, se) = run(pipeline(root, &["down", f, "--robot", "fol-b"]), LONG);
    send_signal(pid, libc::SIGCONT);
    assert_eq!(st.code(), Some(1), "{so}{se}");
    assert!(se.contains("the fleet's viz, pids ["), "{se}");
    // Running again, it lets go: the next `down` removes what was left.
    let (st, so, se) = run(pipeline(root, &["down", f, "--robot", "fol-b"]), LONG);
    assert!(st.success(), "{so}{se}");
    assert!(
        b_prefix.shm_files().is_empty(),
        "{:?}",
        b_prefix.shm_files()
    );
    let (st, so, se) = run(pipeline(root, &["down", f]), LONG);
    assert!(st.success(), "{so}{se}");
    for p in [
        &Prefix(format!("{}1_", base.name())),
        &b_prefix,
        &viz_prefix,
    ] {
        assert!(p.shm_files().is_empty(), "{:?}", p.shm_files());
    }
}
