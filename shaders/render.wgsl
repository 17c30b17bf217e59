// The batch renderer: the camera frames of all N environments in one dispatch.
//
// GPU twin of src/render/cpu.rs (same rays, same intersections, same Lambert shading, same
// quantisation); the host side is src/render/gpu.rs. Output: [N, 3, 32, 64] u8, packed four
// pixels per u32 (little-endian: byte k of a word is pixel 4*w + k), which is byte for byte the
// CPU renderer's buffer.
//
// One workgroup of 256 invocations renders half a frame (16 rows); each invocation shades four
// consecutive pixels of one row, so it writes one whole u32 per channel. The environment's
// primitives are loaded into workgroup memory once. Portable limits only: 3 storage buffers,
// 256 invocations per workgroup, ~3 KiB of workgroup memory.

const W: u32 = 64u;
const H: u32 = 32u;
const ROWS_PER_GROUP: u32 = 16u;
const WORDS_PER_ROW: u32 = 16u; // W / 4
const WORDS_PER_PLANE: u32 = 512u; // W * H / 4
const MAX_PRIMS: u32 = 32u;
const NO_HIT: f32 = 3.0e38;
const EPS_DIR: f32 = 1e-9;

const KIND_BOX: u32 = 0u;
const KIND_SPHERE: u32 = 1u;
const KIND_CYLINDER: u32 = 2u;
const KIND_CAPSULE: u32 = 3u;

// Same layout as `render::Primitive` (80 bytes).
struct Primitive {
    center: vec3<f32>,
    kind: u32,
    axis_x: vec3<f32>,
    half_x: f32,
    axis_y: vec3<f32>,
    half_y: f32,
    axis_z: vec3<f32>,
    half_z: f32,
    colour: vec3<f32>,
    pad: f32,
}

// Same layout as `render::gpu::Params`.
struct Params {
    eye: vec3<f32>,
    n_envs: u32,
    light_dir: vec3<f32>,
    per_env: u32,
    background: vec3<f32>,
    ambient: f32,
    diffuse: f32,
    pad0: f32,
    pad1: f32,
    pad2: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> prims: array<Primitive>;
// World-space unit ray direction of each pixel (xyz), row-major: the CPU renderer's `dirs`.
@group(0) @binding(2) var<storage, read> dirs: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> frames: array<u32>;

var<workgroup> sp: array<Primitive, MAX_PRIMS>;
// The ray origin in each primitive's frame (the same for every pixel).
var<workgroup> so: array<vec3<f32>, MAX_PRIMS>;

struct Hit {
    t: f32,
    n: vec3<f32>,
}

fn miss() -> Hit {
    return Hit(NO_HIT, vec3<f32>(0.0));
}

fn ray_box(o: vec3<f32>, d: vec3<f32>, h: vec3<f32>) -> Hit {
    var t_near = -3.4e38;
    var t_far = 3.4e38;
    var axis = 0u;
    var sgn = 1.0;
    for (var i = 0u; i < 3u; i++) {
        if abs(d[i]) < EPS_DIR {
            if abs(o[i]) > h[i] {
                return miss();
            }
            continue;
        }
        let inv = 1.0 / d[i];
        var t0 = (-h[i] - o[i]) * inv;
        var t1 = (h[i] - o[i]) * inv;
        var s = -1.0;
        if t0 > t1 {
            let tmp = t0;
            t0 = t1;
            t1 = tmp;
            s = 1.0;
        }
        if t0 > t_near {
            t_near = t0;
            axis = i;
            sgn = s;
        }
        t_far = min(t_far, t1);
    }
    if t_near > t_far || t_near <= 0.0 {
        return miss();
    }
    var n = vec3<f32>(0.0);
    n[axis] = sgn;
    return Hit(t_near, n);
}

fn ray_sphere(o: vec3<f32>, d: vec3<f32>, r: f32) -> Hit {
    let b = dot(o, d);
    let c = dot(o, o) - r * r;
    let disc = b * b - c;
    if disc < 0.0 {
        return miss();
    }
    let t = -b - sqrt(disc);
    if t <= 0.0 {
        return miss();
    }
    return Hit(t, (o + d * t) / r);
}

// The side of a cylinder along y (radius r, |y| <= h): shared by the cylinder and the capsule.
fn ray_side(o: vec3<f32>, d: vec3<f32>, r: f32, h: f32) -> Hit {
    let a = d.x * d.x + d.z * d.z;
    if a > EPS_DIR {
        let b = o.x * d.x + o.z * d.z;
        let c = o.x * o.x + o.z * o.z - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - sqrt(disc)) / a;
            let y = o.y + t * d.y;
            if t > 0.0 && abs(y) <= h {
                return Hit(t, vec3<f32>((o.x + t * d.x) / r, 0.0, (o.z + t * d.z) / r));
            }
        }
    }
    return miss();
}

fn ray_cylinder(o: vec3<f32>, d: vec3<f32>, r: f32, h: f32) -> Hit {
    var best = ray_side(o, d, r, h);
    if abs(d.y) > EPS_DIR {
        var cap = -h;
        if o.y > 0.0 {
            cap = h;
        }
        let t = (cap - o.y) / d.y;
        let x = o.x + t * d.x;
        let z = o.z + t * d.z;
        if t > 0.0 && x * x + z * z <= r * r && t < best.t {
            best = Hit(t, vec3<f32>(0.0, sign(cap), 0.0));
        }
    }
    return best;
}

fn ray_capsule(o: vec3<f32>, d: vec3<f32>, r: f32, h: f32) -> Hit {
    var best = ray_side(o, d, r, h);
    let lo = ray_sphere(o - vec3<f32>(0.0, -h, 0.0), d, r);
    if lo.t < best.t {
        best = lo;
    }
    let hi = ray_sphere(o - vec3<f32>(0.0, h, 0.0), d, r);
    if hi.t < best.t {
        best = hi;
    }
    return best;
}

fn intersect(p: Primitive, o: vec3<f32>, d: vec3<f32>) -> Hit {
    switch p.kind {
        case KIND_BOX: {
            return ray_box(o, d, vec3<f32>(p.half_x, p.half_y, p.half_z));
        }
        case KIND_SPHERE: {
            return ray_sphere(o, d, p.half_x);
        }
        case KIND_CYLINDER: {
            return ray_cylinder(o, d, p.half_x, p.half_y);
        }
        case KIND_CAPSULE: {
            return ray_capsule(o, d, p.half_x, p.half_y);
        }
        default: {
            return miss();
        }
    }
}

fn quantise(v: f32) -> u32 {
    return u32(clamp(v, 0.0, 1.0) * 255.0 + 0.5);
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    // Two workgroups per environment; the grid may wrap into y when 2N > 65535.
    let group = wg.x + wg.y * nwg.x;
    let env = group / 2u;
    let per = params.per_env;
    // `env` is uniform across the workgroup, so every invocation reaches the barrier or none does.
    if env >= params.n_envs {
        return;
    }
    if li < per {
        let p = prims[env * per + li];
        sp[li] = p;
        let rel = params.eye - p.center;
        so[li] = vec3<f32>(dot(p.axis_x, rel), dot(p.axis_y, rel), dot(p.axis_z, rel));
    }
    workgroupBarrier();

    let row = (group % 2u) * ROWS_PER_GROUP + li / WORDS_PER_ROW;
    let word = li % WORDS_PER_ROW;
    var packed = vec3<u32>(0u);
    for (var j = 0u; j < 4u; j++) {
        let i = row * W + word * 4u + j;
        let dw = dirs[i].xyz;
        var best_t = NO_HIT;
        var best_k = MAX_PRIMS;
        var best_n = vec3<f32>(0.0);
        for (var k = 0u; k < per; k++) {
            let p = sp[k];
            let d = vec3<f32>(dot(p.axis_x, dw), dot(p.axis_y, dw), dot(p.axis_z, dw));
            let hit = intersect(p, so[k], d);
            if hit.t < best_t {
                best_t = hit.t;
                best_k = k;
                best_n = p.axis_x * hit.n.x + p.axis_y * hit.n.y + p.axis_z * hit.n.z;
            }
        }
        var rgb = params.background;
        if best_k < MAX_PRIMS {
            var n = best_n;
            if dot(n, dw) > 0.0 {
                n = -n;
            }
            let lk = params.ambient + params.diffuse * max(dot(n, params.light_dir), 0.0);
            rgb = sp[best_k].colour * lk;
        }
        packed = packed | (vec3<u32>(quantise(rgb.x), quantise(rgb.y), quantise(rgb.z)) << vec3<u32>(8u * j));
    }
    let base = env * 3u * WORDS_PER_PLANE + row * WORDS_PER_ROW + word;
    frames[base] = packed.x;
    frames[base + WORDS_PER_PLANE] = packed.y;
    frames[base + 2u * WORDS_PER_PLANE] = packed.z;
}
