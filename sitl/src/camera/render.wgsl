// crossroom camera shader: axis-aligned boxes, procedural textures, ambient + sun + lamp.

struct Camera {
    view_proj: mat4x4<f32>,
    eye: vec4<f32>,
};

struct Material {
    color_a: vec4<f32>,
    color_b: vec4<f32>,
    // x: pattern (0 solid, 1 checker, 2 stripes, 3 bricks, 4 noise), y: cell size (m)
    params: vec4<f32>,
};

struct Scene {
    ambient: vec4<f32>,
    sun_dir: vec4<f32>,
    sun_color: vec4<f32>,
    lamp_pos: vec4<f32>,
    lamp_color: vec4<f32>,
    materials: array<Material, 16>,
};

@group(0) @binding(0) var<uniform> camera: Camera;
@group(0) @binding(1) var<uniform> scene: Scene;

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) @interpolate(flat) material: u32,
};

@vertex
fn vs_main(
    @location(0) pos: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) center: vec3<f32>,
    @location(3) material: u32,
    @location(4) half_ext: vec3<f32>,
) -> VsOut {
    let w = center + pos * half_ext;
    var o: VsOut;
    o.clip = camera.view_proj * vec4<f32>(w, 1.0);
    o.world = w;
    o.normal = normal;
    o.material = material;
    return o;
}

fn hash2(p: vec2<f32>) -> f32 {
    let q = fract(p * vec2<f32>(0.1031, 0.1030));
    let r = q + dot(q, q.yx + 33.33);
    return fract((r.x + r.y) * r.x);
}

fn value_noise(p: vec2<f32>) -> f32 {
    let i = floor(p);
    let f = fract(p);
    let u = f * f * (3.0 - 2.0 * f);
    let a = mix(hash2(i), hash2(i + vec2<f32>(1.0, 0.0)), u.x);
    let b = mix(hash2(i + vec2<f32>(0.0, 1.0)), hash2(i + vec2<f32>(1.0, 1.0)), u.x);
    return mix(a, b, u.y);
}

@fragment
fn fs_main(in: VsOut) -> @location(0) vec4<f32> {
    let m = scene.materials[in.material];
    let n = normalize(in.normal);
    var uv: vec2<f32>;
    if abs(n.x) > 0.5 {
        uv = in.world.yz;
    } else if abs(n.y) > 0.5 {
        uv = in.world.xz;
    } else {
        uv = in.world.xy;
    }
    uv = uv / max(m.params.y, 0.01);
    let kind = u32(m.params.x);
    var t = 0.0;
    switch kind {
        case 1u: {
            let c = floor(uv.x) + floor(uv.y);
            t = c - 2.0 * floor(c / 2.0);
        }
        case 2u: {
            t = step(0.5, fract(uv.x));
        }
        case 3u: {
            let row = floor(uv.y * 2.0);
            let x = uv.x + 0.5 * (row - 2.0 * floor(row / 2.0));
            t = select(0.0, 1.0, fract(x) < 0.06 || fract(uv.y * 2.0) < 0.1);
        }
        case 4u: {
            t = value_noise(uv * 3.0);
        }
        default: {}
    }
    let albedo = mix(m.color_a.rgb, m.color_b.rgb, t);
    let sun = max(dot(n, -scene.sun_dir.xyz), 0.0) * scene.sun_color.rgb;
    let l = scene.lamp_pos.xyz - in.world;
    let d2 = dot(l, l);
    let lamp = max(dot(n, l * inverseSqrt(max(d2, 1e-4))), 0.0) * scene.lamp_color.rgb * (60.0 / (60.0 + d2));
    let c = albedo * (scene.ambient.rgb + sun + lamp);
    // Encode for display (gamma 2.2): the image is what a person and the backbone look at.
    return vec4<f32>(pow(min(c, vec3<f32>(1.0)), vec3<f32>(1.0 / 2.2)), 1.0);
}
