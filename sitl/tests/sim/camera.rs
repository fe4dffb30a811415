//! Rendered frames look like the room: for a known pose, the floor, the ceiling, a side wall,
//! the block and the wall obstacle land where an independent pinhole projection says.
//!
//! Needs a graphics adapter (lavapipe on a CPU-only machine: the test command installs it).

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::camera::render::{Renderer, RgbImage};
use crossroom_sitl::room::{Lighting, Material, Pattern, RoomSet, material_slot};
use nalgebra::{UnitQuaternion, Vector3};

const FLOOR: [f32; 3] = [0.0, 0.8, 0.0];
const CEILING: [f32; 3] = [0.9, 0.9, 0.9];
const WALLS: [f32; 3] = [0.0, 0.0, 0.8];
const BLOCK: [f32; 3] = [0.8, 0.0, 0.0];
const WALL_OBSTACLE: [f32; 3] = [0.8, 0.8, 0.0];
const OVERHANG: [f32; 3] = [0.8, 0.0, 0.8];

fn solid(c: [f32; 3]) -> Material {
    Material { pattern: Pattern::Solid, color_a: c, color_b: c, scale: 1.0 }
}

/// Which known colour a pixel is closest to (after the renderer's gamma encoding).
fn classify(p: [u8; 3]) -> &'static str {
    let named = [
        ("floor", FLOOR),
        ("ceiling", CEILING),
        ("walls", WALLS),
        ("block", BLOCK),
        ("wall-obstacle", WALL_OBSTACLE),
        ("overhang", OVERHANG),
    ];
    let enc = |c: [f32; 3]| c.map(|v| 255.0 * v.powf(1.0 / 2.2));
    let d = |c: [f32; 3]| (0..3).map(|i| (p[i] as f32 - enc(c)[i]).powi(2)).sum::<f32>();
    named.iter().min_by(|a, b| d(a.1).total_cmp(&d(b.1))).map(|n| n.0).unwrap_or("none")
}

/// Independent pinhole projection for a camera at `eye` looking along +y (yaw 90°), image
/// right = +x, image up = +z.
fn project(cfg: &CameraConfig, eye: [f32; 3], p: [f32; 3]) -> (u32, u32) {
    let fx = (cfg.width as f32 / 2.0) / (cfg.hfov_deg.to_radians() / 2.0).tan();
    let (dx, dy, dz) = (p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]);
    let u = cfg.width as f32 / 2.0 + fx * dx / dy;
    let v = cfg.height as f32 / 2.0 - fx * dz / dy;
    (u as u32, v as u32)
}

fn render(cfg: CameraConfig, eye: [f32; 3], yaw_deg: f32) -> Vec<RgbImage> {
    let mut room = RoomSet::Rc1.room(0).expect("rc1:0");
    room.materials[material_slot::FLOOR] = solid(FLOOR);
    room.materials[material_slot::CEILING] = solid(CEILING);
    room.materials[material_slot::WALLS] = solid(WALLS);
    room.materials[material_slot::OBSTACLE0] = solid(BLOCK);
    room.materials[material_slot::OBSTACLE0 + 1] = solid(WALL_OBSTACLE);
    room.materials[material_slot::OBSTACLE0 + 2] = solid(OVERHANG);
    // Pure ambient light: every surface shows exactly its colour.
    room.lighting = Lighting {
        ambient: [1.0; 3],
        sun_direction: [0.0, 0.0, -1.0],
        sun_color: [0.0; 3],
        lamp_position: [0.0; 3],
        lamp_color: [0.0; 3],
    };
    let mut r = Renderer::new(cfg).expect("a graphics adapter (install mesa-vulkan-drivers)");
    r.set_room(&room).expect("room fits");
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
    r.render(eye, &rot).expect("render")
}

#[test]
fn surfaces_land_in_their_projected_regions() {
    let cfg = CameraConfig::default();
    let eye = [0.0, -16.0, 1.5];
    let img = &render(cfg, eye, 90.0)[0];
    assert_eq!((img.width, img.height, img.data.len()), (cfg.width, cfg.height, (cfg.width * cfg.height * 3) as usize));
    // rc1:0: block y -9.5..-8.5, 0.75 high; wall x -10..0 at y -0.2..0.2; overhang above 1.5
    // at y 8..10.
    let checks = [
        ([0.0, -12.0, 0.0], "floor"),
        ([0.0, -9.5, 0.4], "block"),
        ([-5.0, -0.2, 2.0], "wall-obstacle"),
        ([0.0, -10.0, 4.0], "ceiling"),
        ([10.0, 0.0, 2.5], "walls"),
        ([3.0, 8.0, 2.5], "overhang"),
    ];
    for (p, want) in checks {
        let (u, v) = project(&cfg, eye, p);
        let got = classify(img.pixel(u, v));
        assert_eq!(got, want, "world point {p:?} projects to pixel ({u}, {v}) = {:?}", img.pixel(u, v));
    }
    // Whole regions, not just points: the bottom rows are floor, the top rows ceiling.
    let row_class = |v: u32| (0..img.width).filter(|&u| classify(img.pixel(u, v)) == "floor").count();
    assert_eq!(row_class(cfg.height - 1), cfg.width as usize, "bottom row is all floor");
    let top = (0..img.width).filter(|&u| classify(img.pixel(u, 0)) == "ceiling").count();
    assert!(top > (cfg.width as usize * 3) / 4, "top row mostly ceiling: {top}");
}

#[test]
fn recovery_cameras_are_yawed() {
    let cfg = CameraConfig { recovery_yaw_deg: Some(30.0), ..CameraConfig::default() };
    let eye = [0.0, -16.0, 1.5];
    let imgs = render(cfg, eye, 90.0);
    assert_eq!(imgs.len(), 3);
    // The centre camera of a rig yawed +30° (left) equals the left recovery camera.
    let turned = render(CameraConfig::default(), eye, 120.0);
    assert_eq!(imgs[1], turned[0]);
    let turned = render(CameraConfig::default(), eye, 60.0);
    assert_eq!(imgs[2], turned[0]);
    assert_ne!(imgs[0], imgs[1]);
}

#[test]
fn rc2_appearance_changes_the_image() {
    let cfg = CameraConfig::default();
    let mut r = Renderer::new(cfg).expect("adapter");
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 90f32.to_radians());
    let mut mean = Vec::new();
    for i in [0, 1] {
        let room = RoomSet::Rc2.room(i).expect("rc2");
        r.set_room(&room).expect("fits");
        let img = r.render([0.0, -16.0, 1.5], &rot).expect("render").remove(0);
        let m: [f64; 3] = [0, 1, 2]
            .map(|c| img.data.iter().skip(c).step_by(3).map(|&b| b as f64).sum::<f64>() / (img.data.len() / 3) as f64);
        mean.push(m);
    }
    let diff: f64 = (0..3).map(|c| (mean[0][c] - mean[1][c]).abs()).sum();
    assert!(diff > 10.0, "two RC2 rooms should look different: mean colours {mean:?}");
}
