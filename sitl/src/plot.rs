//! Top (x–y) and side (y–z) views of a room, its obstacles and flights; grids of rooms as
//! in the paper's figures; line charts (loss curves). All PNG.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

use crate::room::{ObstacleKind, Room};
use crate::sim::Trajectory;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // The font ships in the crate, so plots render the same on every machine.
        let bytes: &'static [u8] = include_bytes!("../assets/DejaVuSansCondensed.ttf");
        if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_err() {
            eprintln!("warning: the embedded plot font failed to load; labels will be missing");
        }
    });
}

/// One flight to draw, with its colour and legend label.
pub struct FlightPlot<'a> {
    /// The flight.
    pub trajectory: &'a Trajectory,
    /// Line colour.
    pub color: RGBColor,
    /// Legend label.
    pub label: String,
}

/// A colour from blue (t = 0) to red (t = 1), for iterations or starts.
pub fn ramp(t: f32) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    RGBColor((30.0 + 215.0 * t) as u8, (60.0 + 40.0 * (1.0 - (2.0 * t - 1.0).abs())) as u8, (235.0 - 205.0 * t) as u8)
}

/// Colour and opacity of an obstacle in the top view (`top`) or the side view.
fn obstacle_style(kind: ObstacleKind, top: bool) -> (RGBColor, f64) {
    match (kind, top) {
        (ObstacleKind::Block, true) => (RGBColor(200, 90, 60), 0.35),
        (ObstacleKind::Wall, true) => (RGBColor(60, 60, 70), 0.9),
        (ObstacleKind::Overhang, true) => (RGBColor(70, 120, 200), 0.25),
        (ObstacleKind::Block, false) => (RGBColor(200, 90, 60), 0.7),
        (ObstacleKind::Wall, false) => (RGBColor(60, 60, 70), 0.2),
        (ObstacleKind::Overhang, false) => (RGBColor(70, 120, 200), 0.7),
    }
}

type TopChart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf32, plotters::coord::types::RangedCoordf32>,
>;

/// The top view's obstacles, then each flight (crashes marked with a red cross), with legend
/// entries; `stroke` is the line width.
fn draw_top(t: &mut TopChart<'_, '_>, room: &Room, flights: &[FlightPlot<'_>], stroke: u32) -> std::io::Result<()> {
    for o in &room.obstacles {
        let b = o.aabb;
        let (color, alpha) = obstacle_style(o.kind, true);
        t.draw_series([Rectangle::new([(b.min[1], b.min[0]), (b.max[1], b.max[0])], color.mix(alpha).filled())])
            .map_err(err)?;
    }
    for f in flights {
        let pts = f.trajectory.rows.iter().map(|r| (r.pose.position[1], r.pose.position[0]));
        let color = f.color;
        t.draw_series(LineSeries::new(pts, color.stroke_width(stroke)))
            .map_err(err)?
            .label(f.label.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color.stroke_width(stroke)));
        if let Some(last) = f.trajectory.rows.last()
            && matches!(last.status, crate::sim::FlightStatus::Crashed(_))
        {
            let p = (last.pose.position[1], last.pose.position[0]);
            t.draw_series([Cross::new(p, 6, RED.stroke_width(2))]).map_err(err)?;
        }
    }
    Ok(())
}

fn err(e: impl std::fmt::Display) -> std::io::Error {
    std::io::Error::other(e.to_string())
}

/// Draw `room` with `flights`: the top view above the side view. Written atomically.
pub fn plot_room(room: &Room, flights: &[FlightPlot<'_>], path: &Path) -> std::io::Result<()> {
    register_font();
    crossroom_io::write_atomic_with(path, |tmp| -> std::io::Result<()> {
        let root = BitMapBackend::new(tmp, (1000, 780)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (top, side) = root.split_vertically(520);
        let (hw, hl, h) = (room.width / 2.0, room.length / 2.0, room.height);
        let mut t = ChartBuilder::on(&top)
            .caption(format!("{} — top view", room.name), ("sans-serif", 22))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d(-hl..hl, -hw..hw)
            .map_err(err)?;
        t.configure_mesh().x_desc("y (m)").y_desc("x (m)").light_line_style(WHITE.mix(0.0)).draw().map_err(err)?;
        for line in [room.start_y, room.goal_y] {
            t.draw_series(LineSeries::new([(line, -hw), (line, hw)], BLACK.mix(0.3))).map_err(err)?;
        }
        draw_top(&mut t, room, flights, 2)?;
        if !flights.is_empty() && flights.len() <= 12 {
            t.configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK.mix(0.3))
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(err)?;
        }
        let mut s = ChartBuilder::on(&side)
            .caption("side view", ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d(-hl..hl, 0.0f32..h)
            .map_err(err)?;
        s.configure_mesh().x_desc("y (m)").y_desc("z (m)").light_line_style(WHITE.mix(0.0)).draw().map_err(err)?;
        for o in &room.obstacles {
            let b = o.aabb;
            let (color, alpha) = obstacle_style(o.kind, false);
            s.draw_series([Rectangle::new([(b.min[1], b.min[2]), (b.max[1], b.max[2])], color.mix(alpha).filled())])
                .map_err(err)?;
        }
        for f in flights {
            let pts = f.trajectory.rows.iter().map(|r| (r.pose.position[1], r.pose.position[2]));
            s.draw_series(LineSeries::new(pts, f.color.stroke_width(2))).map_err(err)?;
        }
        root.present().map_err(err)?;
        Ok(())
    })
    .map_err(std::io::Error::other)
}

/// One room of a grid figure: the room and the flights in it.
pub struct RoomPanel<'a> {
    /// The room.
    pub room: &'a Room,
    /// Its flights.
    pub flights: Vec<FlightPlot<'a>>,
}

/// Top views of many rooms in a grid of `cols` columns, one PNG (as the paper's figures):
/// each panel shows the obstacles and every flight, crashes marked with a red cross. The
/// legend of the first panel names the colours. Written atomically.
pub fn plot_room_grid(title: &str, panels: &[RoomPanel<'_>], cols: usize, path: &Path) -> std::io::Result<()> {
    register_font();
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let (pw, ph) = (420u32, 250u32);
    crossroom_io::write_atomic_with(path, |tmp| -> std::io::Result<()> {
        let root = BitMapBackend::new(tmp, (pw * cols as u32, ph * rows as u32 + 40)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (head, body) = root.split_vertically(40);
        head.draw_text(title, &("sans-serif", 24).into_text_style(&head), (12, 8)).map_err(err)?;
        let areas = body.split_evenly((rows, cols));
        for (panel, area) in panels.iter().zip(areas) {
            let room = panel.room;
            let (hw, hl) = (room.width / 2.0, room.length / 2.0);
            let mut t = ChartBuilder::on(&area)
                .caption(&room.name, ("sans-serif", 16))
                .margin(6)
                .x_label_area_size(18)
                .y_label_area_size(28)
                .build_cartesian_2d(-hl..hl, -hw..hw)
                .map_err(err)?;
            t.configure_mesh().light_line_style(WHITE.mix(0.0)).label_style(("sans-serif", 11)).draw().map_err(err)?;
            draw_top(&mut t, room, &panel.flights, 2)?;
            if std::ptr::eq(panel, &panels[0]) && !panel.flights.is_empty() {
                t.configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK.mix(0.3))
                    .label_font(("sans-serif", 11))
                    .draw()
                    .map_err(err)?;
            }
        }
        root.present().map_err(err)?;
        Ok(())
    })
    .map_err(std::io::Error::other)
}

/// One line of a chart: label, colour, (x, y) points.
pub type Series = (String, RGBColor, Vec<(f32, f32)>);

/// A line chart (loss curves): each series is a label, a colour and (x, y) points; y is on
/// a log scale when it spans a decade or more, linear otherwise. Written atomically.
pub fn plot_lines(title: &str, x_desc: &str, y_desc: &str, series: &[Series], path: &Path) -> std::io::Result<()> {
    register_font();
    crossroom_io::write_atomic_with(path, |tmp| -> std::io::Result<()> {
        let root = BitMapBackend::new(tmp, (800, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let pts = series.iter().flat_map(|s| s.2.iter()).filter(|p| p.1.is_finite());
        let (mut x1, mut y0, mut y1) = (1.0f32, f32::INFINITY, 0.0f32);
        for &(x, y) in pts {
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if !y0.is_finite() || y0 <= 0.0 {
            y0 = 1e-3;
        }
        let y1 = y1.max(y0 * 1.5);
        let mut b = ChartBuilder::on(&root);
        b.caption(title, ("sans-serif", 22)).margin(12).x_label_area_size(36).y_label_area_size(56);
        // A log axis for curves spanning a decade or more; within one it would carry no
        // labels (they sit at powers of ten), so a linear one.
        if y1 / y0 >= 10.0 {
            let c = b.build_cartesian_2d(0.0f32..x1, (y0 * 0.9..y1 * 1.1).log_scale()).map_err(err)?;
            draw_lines(c, x_desc, y_desc, series)?;
        } else {
            let pad = (y1 - y0) * 0.05;
            let c = b.build_cartesian_2d(0.0f32..x1, (y0 - pad).max(0.0)..y1 + pad).map_err(err)?;
            draw_lines(c, x_desc, y_desc, series)?;
        }
        root.present().map_err(err)?;
        Ok(())
    })
    .map_err(std::io::Error::other)
}

/// A chart of few measured points (learning curves): each series a line through its points
/// with a marker on each, y linear from 0 to `y_max`, x from 0. Written atomically.
pub fn plot_points(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
    y_max: f32,
    path: &Path,
) -> std::io::Result<()> {
    register_font();
    crossroom_io::write_atomic_with(path, |tmp| -> std::io::Result<()> {
        let root = BitMapBackend::new(tmp, (800, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let x1 = series.iter().flat_map(|s| s.2.iter()).map(|p| p.0).fold(1.0f32, f32::max) * 1.1;
        let mut c = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0f32..x1, 0.0f32..y_max)
            .map_err(err)?;
        c.configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()
            .map_err(err)?;
        for (label, color, p) in series {
            let color = *color;
            let pts: Vec<(f32, f32)> = p.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
            c.draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
                .map_err(err)?
                .label(label.clone())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2)));
            c.draw_series(pts.iter().map(|&q| Circle::new(q, 4, color.filled()))).map_err(err)?;
        }
        c.configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
        Ok(())
    })
    .map_err(std::io::Error::other)
}

/// The series, mesh and legend of [`plot_lines`] on chart `c` (either y scale).
fn draw_lines<'a, Y>(
    mut c: ChartContext<'a, BitMapBackend<'a>, Cartesian2d<plotters::coord::types::RangedCoordf32, Y>>,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
) -> std::io::Result<()>
where
    Y: Ranged<ValueType = f32> + plotters::coord::ranged1d::ValueFormatter<f32>,
{
    c.configure_mesh().x_desc(x_desc).y_desc(y_desc).draw().map_err(err)?;
    for (label, color, p) in series {
        let color = *color;
        c.draw_series(LineSeries::new(p.iter().copied().filter(|p| p.1.is_finite()), color.stroke_width(2)))
            .map_err(err)?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    c.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK.mix(0.3)).draw().map_err(err)?;
    Ok(())
}

/// A montage of camera frames with a caption under each (for checking data by eye): `cols`
/// frames per row, every frame the size of the first. Written atomically as PNG.
pub fn montage(frames: &[(crate::camera::render::RgbImage, String)], cols: usize, path: &Path) -> std::io::Result<()> {
    register_font();
    let Some((first, _)) = frames.first() else { return Err(std::io::Error::other("no frames for the montage")) };
    let (fw, fh) = (first.width as usize, first.height as usize);
    let caption = 34;
    let cols = cols.clamp(1, frames.len());
    let rows = frames.len().div_ceil(cols);
    let (w, h) = (cols * (fw + 4), rows * (fh + caption));
    let mut buf = vec![255u8; w * h * 3];
    for (k, (img, _)) in frames.iter().enumerate() {
        if img.width as usize != fw || img.height as usize != fh {
            return Err(std::io::Error::other("montage frames differ in size"));
        }
        let (x0, y0) = ((k % cols) * (fw + 4), (k / cols) * (fh + caption));
        for y in 0..fh {
            let dst = ((y0 + y) * w + x0) * 3;
            buf[dst..dst + fw * 3].copy_from_slice(&img.data[y * fw * 3..(y + 1) * fw * 3]);
        }
    }
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
        for (k, (_, text)) in frames.iter().enumerate() {
            let (x0, y0) = ((k % cols) * (fw + 4), (k / cols) * (fh + caption) + fh);
            for (i, line) in text.lines().take(2).enumerate() {
                root.draw_text(
                    line,
                    &("sans-serif", 12).into_text_style(&root),
                    (x0 as i32 + 2, (y0 + 2 + 15 * i) as i32),
                )
                .map_err(err)?;
            }
        }
        root.present().map_err(err)?;
    }
    crate::camera::render::RgbImage { width: w as u32, height: h as u32, data: buf }.save_png(path)
}
