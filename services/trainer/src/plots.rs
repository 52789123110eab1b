//! PNG plots in the style of the paper's figures: true versus predicted class over time with
//! mispredictions circled (Figs. 4, 9, 10), and for locations the robot's path with the
//! positions of mispredicted frames circled (Fig. 7), drawn over the world's walls and obstacles
//! ([`echoloc_scene::plan`]).

use crate::protocol::Prepared;
use crate::TrainError;
use echoloc_scene::plan::FloorPlan;
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Fonts tried for the labels (Debian's fonts-dejavu-core, which deploy/setup installs).
const FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// A plotting failure as the error of writing `path`.
pub fn plot_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    }
}

/// Registers the label font once; an error names the files looked for.
pub fn font() -> Result<(), TrainError> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let path = FONTS
            .iter()
            .find(|p| Path::new(p).is_file())
            .ok_or_else(|| {
                format!(
                    "no font for the plot labels: install fonts-dejavu-core (looked for {})",
                    FONTS.join(", ")
                )
            })?;
        let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
        // plotters keeps the font for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{path}: not a usable font"))
    })
    .clone()
    .map_err(|m| plot_err(Path::new(FONTS[0]), m))
}

/// The window of raw frames a time plot shows: `len` frames from the middle of the data.
fn window(total: usize, len: usize) -> std::ops::Range<usize> {
    let len = len.min(total);
    let start = (total - len) / 2;
    start..start + len
}

/// True (grey line) versus predicted (black dots) class per raw frame of the test folds, with
/// mispredictions circled. "None" is drawn as class 0 and the classes as 1..=n, as in the paper.
pub fn classes_over_time(
    path: &Path,
    title: &str,
    truth: &[i32],
    predicted: &[i32],
    classes: usize,
    frames: usize,
) -> Result<PathBuf, TrainError> {
    font()?;
    let w = window(truth.len(), frames);
    let root = BitMapBackend::new(path, (1400, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let y = |c: i32| (c + 1) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(14)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(w.start as f64..w.end as f64, -0.5..classes as f64 + 0.5)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("time step (raw frames, test folds)")
        .y_desc(if truth.contains(&-1) || predicted.contains(&-1) {
            "class (0 = none)"
        } else {
            "class"
        })
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    let grey = RGBColor(150, 150, 150);
    chart
        .draw_series(LineSeries::new(
            w.clone().map(|i| (i as f64, y(truth[i]))),
            grey.stroke_width(3),
        ))
        .map_err(|e| plot_err(path, e))?
        .label("actual")
        .legend(move |(x, yy)| PathElement::new(vec![(x, yy), (x + 20, yy)], grey.stroke_width(3)));
    // One marker per 10 frames keeps the figure readable; mispredictions are all circled.
    chart
        .draw_series(
            w.clone()
                .step_by(10)
                .map(|i| Circle::new((i as f64, y(predicted[i])), 1, BLACK.filled())),
        )
        .map_err(|e| plot_err(path, e))?
        .label("predicted")
        .legend(|(x, yy)| Circle::new((x + 10, yy), 2, BLACK.filled()));
    chart
        .draw_series(
            w.clone()
                .step_by(10)
                .filter(|i| predicted[*i] != truth[*i])
                .map(|i| Circle::new((i as f64, y(predicted[i])), 5, RED.stroke_width(1))),
        )
        .map_err(|e| plot_err(path, e))?
        .label("misprediction")
        .legend(|(x, yy)| Circle::new((x + 10, yy), 5, RED.stroke_width(1)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(path.to_path_buf())
}

/// Accuracy (%) against raw frames learned, one line per series (label, points): online
/// learning's curves (`trainer learn --plot`).
pub fn learning_curves(
    path: &Path,
    title: &str,
    series: &[(&str, Vec<(f64, f64)>)],
) -> Result<PathBuf, TrainError> {
    font()?;
    let root = BitMapBackend::new(path, (1000, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let x_max = series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|(x, _)| *x))
        .fold(1.0f64, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..x_max, 0.0..100.0)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("raw frames learned online (after any pretraining)")
        .y_desc("raw frames right (%)")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    let colours = [RGBColor(150, 150, 150), BLACK, RED, BLUE];
    for (k, (label, points)) in series.iter().enumerate() {
        let c = colours[k % colours.len()];
        chart
            .draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(2)))
            .map_err(|e| plot_err(path, e))?
            .label(*label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        chart
            .draw_series(points.iter().map(|p| Circle::new(*p, 3, c.filled())))
            .map_err(|e| plot_err(path, e))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(path.to_path_buf())
}

/// Walls and fixed obstacles (dark grey) and the moving obstacles' paths (dashed blue).
const SOLID: RGBColor = RGBColor(90, 90, 90);
const MOVING: RGBColor = RGBColor(40, 90, 200);

/// The extent of `plan`'s solids and paths and the points in `more`, m: (x0, x1, y0, y1); a
/// metre round the origin when there is nothing to draw.
pub fn extent(plan: &FloorPlan, more: impl IntoIterator<Item = [f64; 2]>) -> (f64, f64, f64, f64) {
    let solids = plan.solids.iter().flat_map(|s| s.outline.iter().copied());
    let moving = plan.moving.iter().flat_map(|m| m.path.iter().copied());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for [x, y] in solids.chain(moving).chain(more) {
        if x.is_finite() && y.is_finite() {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
    }
    if x0 > x1 {
        return (-0.5, 0.5, -0.5, 0.5);
    }
    // A single point, or a line: half a metre round it, so that the figure has an area.
    let widen = |lo: f64, hi: f64| {
        if hi - lo < 1e-3 {
            (lo - 0.25, hi + 0.25)
        } else {
            (lo, hi)
        }
    };
    let ((x0, x1), (y0, y1)) = (widen(x0, x1), widen(y0, y1));
    (x0, x1, y0, y1)
}

/// The floor plan of `world` for the figure written to `path`. A world whose MJCF does not
/// compile here, or geoms it cannot outline, are said, and the figure is drawn without them:
/// a figure is no reason to lose the training run it belongs to.
pub fn floor_plan(world: &echoloc_world::World, path: &Path) -> FloorPlan {
    match echoloc_scene::plan::floor_plan(world) {
        Ok(plan) => {
            if !plan.not_drawn.is_empty() {
                tracing::warn!(
                    "{}: the walls of world '{}' are drawn without {} (meshes, height fields or \
                     planes that are not the floor)",
                    path.display(),
                    world.name,
                    plan.not_drawn.join(", ")
                );
            }
            plan
        }
        Err(e) => {
            tracing::warn!("{}: drawn without the walls: {e}", path.display());
            FloorPlan::default()
        }
    }
}

/// Draws `plan` on `chart` (written to `path`): what is under a map figure's data.
pub fn draw_floor_plan<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    plan: &FloorPlan,
    path: &Path,
) -> Result<(), TrainError> {
    let outlines = plan.solids.iter().map(|s| {
        let points: Vec<(f64, f64)> = s.outline.iter().map(|&[x, y]| (x, y)).collect();
        Polygon::new(points, SOLID.filled())
    });
    chart.draw_series(outlines).map_err(|e| plot_err(path, e))?;
    for m in &plan.moving {
        let mut points: Vec<(f64, f64)> = m.path.iter().map(|&[x, y]| (x, y)).collect();
        if m.closed {
            points.extend(points.first().copied());
        }
        chart
            .draw_series(std::iter::once(DashedPathElement::new(
                points.clone(),
                4,
                3,
                MOVING.stroke_width(2),
            )))
            .map_err(|e| plot_err(path, e))?;
        // Each end of a back-and-forth run is marked, so that a short run is seen.
        if !m.closed {
            let ends = [points.first(), points.last()].into_iter().flatten();
            chart
                .draw_series(ends.map(|&(x, y)| Circle::new((x, y), 3, MOVING.filled())))
                .map_err(|e| plot_err(path, e))?;
        }
    }
    Ok(())
}

/// The robot's path in the world (grey) over its walls and obstacles, the labelled points, and
/// the positions of frames whose location was mispredicted (red circles): the paper's occupancy
/// plot.
pub fn occupancy(
    path: &Path,
    title: &str,
    prepared: &Prepared,
    predicted: &[i32],
    world: &echoloc_world::World,
) -> Result<PathBuf, TrainError> {
    font()?;
    let plan = floor_plan(world, path);
    let positions: Vec<(f64, f64)> = prepared
        .positions
        .iter()
        .map(|&(x, y)| (f64::from(x), f64::from(y)))
        .collect();
    let (x0, x1, y0, y1) = extent(
        &plan,
        positions
            .iter()
            .map(|&(x, y)| [x, y])
            .chain(world.points.iter().map(|p| [p.x, p.y])),
    );
    let pad = 0.05;
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    let side = 900;
    let aspect = (y1 - y0) / (x1 - x0);
    let root =
        BitMapBackend::new(path, (side, (side as f64 * aspect) as u32 + 80)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    draw_floor_plan(&mut chart, &plan, path)?;
    let grey = RGBColor(170, 170, 170);
    chart
        .draw_series(
            positions
                .iter()
                .step_by(5)
                .map(|&(x, y)| Circle::new((x, y), 1, grey.filled())),
        )
        .map_err(|e| plot_err(path, e))?;
    chart
        .draw_series(
            positions
                .iter()
                .zip(&prepared.raw_labels)
                .zip(predicted)
                .step_by(20)
                .filter(|((_, t), p)| t != p)
                .map(|((&(x, y), _), _)| Circle::new((x, y), 4, RED.stroke_width(1))),
        )
        .map_err(|e| plot_err(path, e))?;
    for p in &world.points {
        chart
            .draw_series(std::iter::once(Circle::new((p.x, p.y), 4, BLACK.filled())))
            .map_err(|e| plot_err(path, e))?;
        chart
            .draw_series(std::iter::once(Text::new(
                p.name.clone(),
                (p.x + 0.012, p.y + 0.012),
                ("sans-serif", 16),
            )))
            .map_err(|e| plot_err(path, e))?;
    }
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(path.to_path_buf())
}

/// The paper-style figures of one reservoir's test folds for `task`, into `out_dir`: the
/// timeline (`timeline_file`), and for locations the occupancy (`occupancy_file`). Returns the
/// files.
pub fn task_figures(
    out_dir: &Path,
    timeline_file: &str,
    occupancy_file: &str,
    task: echoloc_schemas::Task,
    result: &crate::protocol::ReservoirResult,
    prepared: &Prepared,
    world: &echoloc_world::World,
) -> Result<Vec<PathBuf>, TrainError> {
    let mut files = vec![classes_over_time(
        &out_dir.join(timeline_file),
        &format!(
            "{task}: true vs predicted, test folds, reservoir seed {} ({:.1} % right)",
            result.seed,
            100.0 * result.test
        ),
        &prepared.raw_labels,
        &result.predictions,
        prepared.classes,
        6000,
    )?];
    if task == echoloc_schemas::Task::Locations {
        files.push(occupancy(
            &out_dir.join(occupancy_file),
            "locations: path (grey) among the walls, points, mispredicted frames circled (test folds)",
            prepared,
            &result.predictions,
            world,
        )?);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_is_centred_and_bounded() {
        assert_eq!(window(100, 10), 45..55);
        assert_eq!(window(5, 10), 0..5);
    }

    /// The walls are drawn where they are: p2's north wall (y 0.60..0.62 m) and its box in room 3
    /// are wall-coloured at their centres, the middle of room 1 is not; e2-moving's first
    /// obstacle's run is drawn, its two ends marked.
    #[test]
    fn the_floor_plan_is_drawn_where_the_walls_are() {
        let pixel_at = |name: &str, at: &[[f64; 2]]| -> Vec<[u8; 3]> {
            let world = echoloc_world::load_reference(name).unwrap();
            let plan = floor_plan(&world, Path::new("test.png"));
            let (w, h) = (400u32, 400u32);
            let mut buf = vec![255u8; (w * h * 3) as usize];
            {
                let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
                let mut chart = ChartBuilder::on(&root)
                    .build_cartesian_2d(-0.7..0.7, -0.7..0.7)
                    .unwrap();
                draw_floor_plan(&mut chart, &plan, Path::new("test.png")).unwrap();
                root.present().unwrap();
            }
            at.iter()
                .map(|&[x, y]| {
                    let px = ((x + 0.7) / 1.4 * f64::from(w)) as u32;
                    let py = ((0.7 - y) / 1.4 * f64::from(h)) as u32;
                    let i = 3 * (py * w + px) as usize;
                    [buf[i], buf[i + 1], buf[i + 2]]
                })
                .collect()
        };
        let solid = [SOLID.0, SOLID.1, SOLID.2];
        let p2 = pixel_at("p2", &[[0.0, 0.61], [-0.30, -0.375], [-0.30, 0.30]]);
        assert_eq!(p2, [solid, solid, [255, 255, 255]]);
        let world = echoloc_world::load_reference("e2-moving").unwrap();
        let [a, b] = [world.obstacles[0].path[0], world.obstacles[0].path[1]];
        let end = pixel_at("e2-moving", &[a, b]);
        assert_eq!(end, [[MOVING.0, MOVING.1, MOVING.2]; 2]);
    }

    #[test]
    fn a_class_plot_is_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.png");
        let truth: Vec<i32> = (0..2000).map(|i| (i / 300) % 4).collect();
        let pred: Vec<i32> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| if i % 97 == 0 { -1 } else { *t })
            .collect();
        classes_over_time(&p, "rooms", &truth, &pred, 4, 1500).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
}
