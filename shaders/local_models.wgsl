// The local models M_n, R_n of every ITM node, evaluated for a whole batch of queries in one
// dispatch. GPU twin of `LocalModels::evaluate_into` (src/world_model/local_models.rs); host side
// src/world_model/gpu.rs.
//
// params: [slots, STRIDE] f32, per slot (offsets in floats; x = [φ (16), a (2)]):
//   W1ᵀ [18][20] at 0, b1 [20] at 360, W2ᵀ [20][16] at 380, b2 [16] at 700, w_R [20] at 716,
//   b_R at 736, padding to 744.
// queries: [B, 20] f32 (= `Query`: φ 16, a 2, node as u32 bits, pad).
// out: [B, 17] f32: φ̂_{t+1} (16), r̂_t.
// h = tanh(W1 x + b1), φ̂ = W2 h + b2, r̂ = w_R·h + b_R (§V: 18 → 20 tanh → 16 + 1 linear).

const STRIDE: u32 = 744u;
const IN: u32 = 18u;
const HIDDEN: u32 = 20u;
const LATENT: u32 = 16u;
const OUT: u32 = 17u;
const QUERY: u32 = 20u;
const W1: u32 = 0u;
const B1: u32 = 360u;
const W2: u32 = 380u;
const B2: u32 = 700u;
const WR: u32 = 716u;
const BR: u32 = 736u;

struct Params {
    n_queries: u32,
    slots: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> weights: array<f32>;
@group(0) @binding(2) var<storage, read> queries: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// The rational tanh of the CPU path (`tanh_fast`, Eigen/XLA's approximation, |error| < 1e-6).
fn tanh_fast(x_in: f32) -> f32 {
    let x = clamp(x_in, -7.9053111, 7.9053111);
    let x2 = x * x;
    var p = -2.76076847742355e-16;
    p = p * x2 + 2.00018790482477e-13;
    p = p * x2 - 8.60467152213735e-11;
    p = p * x2 + 5.12229709037114e-8;
    p = p * x2 + 1.48572235717979e-5;
    p = p * x2 + 6.37261928875436e-4;
    p = p * x2 + 4.89352455891786e-3;
    p = p * x;
    var q = 1.19825839466702e-6;
    q = q * x2 + 1.18534705686654e-4;
    q = q * x2 + 2.26843463243900e-3;
    q = q * x2 + 4.89352518554385e-3;
    return p / q;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= params.n_queries {
        return;
    }
    let q = i * QUERY;
    let node = bitcast<u32>(queries[q + 18u]);
    if node >= params.slots {
        for (var o = 0u; o < OUT; o++) {
            out[i * OUT + o] = 0.0;
        }
        return;
    }
    let p = node * STRIDE;
    var h: array<f32, 20>;
    for (var k = 0u; k < HIDDEN; k++) {
        h[k] = weights[p + B1 + k];
    }
    for (var j = 0u; j < IN; j++) {
        let xj = queries[q + j];
        let row = p + W1 + j * HIDDEN;
        for (var k = 0u; k < HIDDEN; k++) {
            h[k] = h[k] + xj * weights[row + k];
        }
    }
    var r = weights[p + BR];
    for (var k = 0u; k < HIDDEN; k++) {
        h[k] = tanh_fast(h[k]);
        r = r + h[k] * weights[p + WR + k];
    }
    for (var o = 0u; o < LATENT; o++) {
        var y = weights[p + B2 + o];
        for (var k = 0u; k < HIDDEN; k++) {
            y = y + h[k] * weights[p + W2 + k * LATENT + o];
        }
        out[i * OUT + o] = y;
    }
    out[i * OUT + LATENT] = r;
}
