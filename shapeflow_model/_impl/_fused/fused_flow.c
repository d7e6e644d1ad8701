/* A fully fused CPU engine for one leg of the ShapeFlow ODE: the flow MLP h(x, z(t)) evaluated inside a
 * fixed-grid RK4 solve (torchdiffeq's "rk4", the 3/8 rule), forward and backward, for tiles of points that
 * stay in the L1/L2 cache from the first stage to the last.
 *
 * Why: the light flow network (3 -> 64 -> 64 -> 64 -> 3) is too small for a framework. Each layer of each
 * of the 32 evaluations of a training step is a separate kernel over a (B N, 64) tensor that does not fit
 * in the cache, so eager PyTorch spends most of a step streaming activations through memory. Every point's
 * trajectory is independent (the ODE is pointwise), so a tile of TILE points can be integrated through the
 * whole leg with its activations in registers and a few kilobytes of scratch.
 *
 * Backward (discretise-then-optimise, i.e. exactly what autograd computes through the solver): per tile,
 * every stage's activations are read from a tile-local tape, then the RK4 steps are reversed stage by
 * stage. The tape is either kept by the forward pass (`tapes`, ~70 MB per light training leg) or, without
 * it, recomputed per tile by solving the leg again into a few hundred KB that stay in cache: which is
 * faster depends on the target (its compute against its memory bandwidth; fused.py's TARGETS, measured by
 * bench/tune_engine.py). Parameter gradients accumulate into the
 * caller's buffers (one set per calling thread: the Python side splits the tiles between threads and adds
 * the sets up).
 *
 * Portable C11 with GCC/Clang vector extensions, compiled once per target (shapeflow_model/fused.py's
 * TARGETS): the vector width VL (16 floats for AVX-512, 8 for AVX2, 4 for SSE2 and NEON) and the register
 * blocks of the dense products (PB points by NB vectors of outputs; RB rows of a weight gradient) are
 * macros set by the build, so that each target's accumulators fit its register file (32 AVX-512 registers
 * of 16 floats, 16 AVX2 registers of 8). No libm in the vector code: ELU's expm1 is a polynomial
 * within ~1 ulp (x86 builds take min and max from the intrinsics: C's vector extensions lack them). The tape
 * does not keep layer 0's activations: the backward recomputes them from the stage input (3 products per
 * output, cheaper than reading them back from memory).
 *
 * Layouts (float32, row-major, contiguous):
 *   x       (B, N, 3)        points of B rows (each row its own latent context)
 *   ctx_a   (B, S)           latent part of the input-fed layers at t = 0:  A = W_z z0 + b_in
 *   ctx_d   (B, S)           its rate:  the layers see A + t D at time t
 *   scale   (B)              the leg's velocity scale (|z| for a hub leg)
 *   grid    (steps + 1)      the time grid (t0 ... t1, either direction)
 *   meta    int[4 + 2 L]     L, S, activation, widths[L], fed_offset[L] (-1: layer not fed with x and z),
 *                            mirror axis (-1: none; else the field is h(x) = (g(x) + R g(Rx)) / 2 with R the
 *                            reflection of that axis, so that h(Rx) = R h(x): the mirror-symmetric flow)
 *   params  float[]          see param_layout() below: wx (3, S); per hidden layer k >= 1: W_k (w_{k-1}, w_k),
 *                            WT_k (w_k, w_{k-1}), b_k (w_k, zeros for fed layers); WoT (3, w_L); bo (3)
 *   grads   float[]          gwx (3, S); per k >= 1: gW_k (w_{k-1}, w_k), gb_k (w_k); gWoT (3, w_L); gbo (3)
 * Hidden widths must be multiples of 16 (the Python side checks, and uses the torch path otherwise), so that
 * every target's vectors and blocks divide them.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifndef VL
#define VL 16 /* floats per vector */
#endif
#ifndef TILE
#define TILE 16 /* points integrated together (a multiple of PB) */
#endif
#ifndef PB
#define PB 4 /* points per register block of the dense products */
#endif
#ifndef NB
#define NB 4 /* vectors of outputs per register block */
#endif
#ifndef RB
#define RB 4 /* rows of a weight gradient per register block (divides 16) */
#endif
#define MAX_LAYERS 8
#if TILE % PB || TILE % 2 || 16 % RB || 16 % VL
#error "TILE must be even and a multiple of PB, and RB and VL must divide 16"
#endif

typedef float vf __attribute__((vector_size(4 * VL)));
typedef int32_t vi __attribute__((vector_size(4 * VL)));

enum { ACT_ELU = 0, ACT_RELU = 1, ACT_LEAKY = 2 };

static inline vf ld(const float *p) {
    vf v;
    memcpy(&v, p, sizeof v);
    return v;
}
static inline void st(float *p, vf v) { memcpy(p, &v, sizeof v); }
static inline vf splat(float s) { return (vf){0} + s; }
static inline vf vselect(vi mask, vf a, vf b) { return (vf)(((vi)a & mask) | ((vi)b & ~mask)); }
/* Sum of the lanes by halving (log2 VL shuffle + add pairs instead of a serial chain of scalar adds). */
static inline float hsum(vf v) {
#if VL == 16
    v += __builtin_shufflevector(v, v, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7);
    v += __builtin_shufflevector(v, v, 4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11);
    v += __builtin_shufflevector(v, v, 2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13);
    v += __builtin_shufflevector(v, v, 1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14);
#elif VL == 8
    v += __builtin_shufflevector(v, v, 4, 5, 6, 7, 0, 1, 2, 3);
    v += __builtin_shufflevector(v, v, 2, 3, 0, 1, 6, 7, 4, 5);
    v += __builtin_shufflevector(v, v, 1, 0, 3, 2, 5, 4, 7, 6);
#elif VL == 4
    v += __builtin_shufflevector(v, v, 2, 3, 0, 1);
    v += __builtin_shufflevector(v, v, 1, 0, 3, 2);
#else
#error "VL must be 4, 8 or 16"
#endif
    return v[0];
}

/* Lane-wise minimum and maximum; NaN in b gives NaN (as the x86 instructions do with their second operand). */
#if defined(__AVX512F__) && VL == 16
#include <immintrin.h>
static inline vf vmin(vf a, vf b) { return (vf)_mm512_min_ps((__m512)a, (__m512)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm512_max_ps((__m512)a, (__m512)b); }
#elif defined(__AVX__) && VL == 8
#include <immintrin.h>
static inline vf vmin(vf a, vf b) { return (vf)_mm256_min_ps((__m256)a, (__m256)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm256_max_ps((__m256)a, (__m256)b); }
#elif defined(__SSE__) && VL == 4
#include <immintrin.h>
static inline vf vmin(vf a, vf b) { return (vf)_mm_min_ps((__m128)a, (__m128)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm_max_ps((__m128)a, (__m128)b); }
#else
static inline vf vmin(vf a, vf b) { return vselect(a < b, a, b); }
static inline vf vmax(vf a, vf b) { return vselect(a > b, a, b); }
#endif

/* exp(x) - 1 for x <= 0 (x clamped below at -87, where exp reaches the smallest normal numbers): x = n ln2 + r
 * with |r| <= ln2 / 2, exp(r) = 1 + r + r^2 P(r) (P a degree-4 fit, within ~1 ulp), then
 * exp(x) - 1 = (r + r^2 P) 2^n + (2^n - 1), which keeps expm1's accuracy near 0 (n = 0 there). */
static inline vf expm1_neg(vf x) {
    x = vmax(splat(-87.0f), x);
    const float magic = 12582912.0f; /* 1.5 * 2^23: adding it rounds to an integer, kept in the low bits */
    vf t = x * 1.44269504088896341f + magic;
    vf n = t - magic;
    vf r = x - n * 0.693147181f; /* one step: ln2's rounding error times n stays below the result's ulp */
    vf p = splat(1.3753e-3f);
    p = p * r + 8.36891e-3f;
    p = p * r + 4.166951e-2f;
    p = p * r + 1.6666518e-1f;
    p = p * r + 4.9999988e-1f;
    vf q = p * (r * r) + r;
    vi bits;
    memcpy(&bits, &t, sizeof bits);
    vi e = (bits - 0x4B400000 + 127) << 23; /* t's bits minus magic's: n; as a float exponent, 2^n */
    vf s;
    memcpy(&s, &e, sizeof s);
    return q * s + (s - 1.0f);
}

/* ELU is max(v, exp(min(v, 0)) - 1): exp(v) - 1 >= v everywhere, with equality only at 0. */
static inline vf act_fwd(vf v, int act) {
    if (act == ACT_ELU) return vmax(expm1_neg(vmin(splat(0.0f), v)), v);
    vi pos = v > 0.0f;
    if (act == ACT_RELU) return vselect(pos, v, splat(0.0f));
    return vselect(pos, v, v * 0.01f); /* torch's leaky_relu default slope */
}

/* The activation's derivative from its OUTPUT h (ELU: h + 1 = exp(pre) below zero). */
static inline vf act_grad(vf h, int act) {
    if (act == ACT_ELU) return vmin(splat(1.0f), h + 1.0f); /* 1 above zero, h + 1 = exp(pre) below */
    vi pos = h > 0.0f;
    if (act == ACT_RELU) return vselect(pos, splat(1.0f), splat(0.0f));
    return vselect(pos, splat(1.0f), splat(0.01f));
}

typedef struct {
    int L, S, act;
    int w[MAX_LAYERS], fed[MAX_LAYERS];
    const float *wx, *W[MAX_LAYERS], *WT[MAX_LAYERS], *b[MAX_LAYERS], *woT, *bo;
    int tape_floats; /* per point and evaluation: 3 (stage input) + widths of layers 1.. + 3 (raw output) */
    int mirror;      /* reflected axis, or -1 */
    int slots;       /* MLP evaluations per RK4 stage: 2 with a mirror (at x and at Rx), else 1 */
} Net;

static int net_init(Net *net, const int32_t *meta, const float *params) {
    net->L = meta[0];
    net->S = meta[1];
    net->act = meta[2];
    if (net->L < 1 || net->L > MAX_LAYERS) return -1;
    int sumw = 0;
    for (int k = 0; k < net->L; k++) {
        net->w[k] = meta[3 + k];
        net->fed[k] = meta[3 + net->L + k];
        if (net->w[k] % 16 != 0) return -2;
        sumw += net->w[k];
    }
    if (net->fed[0] < 0) return -3;
    const float *p = params;
    net->wx = p;
    p += 3 * net->S;
    for (int k = 1; k < net->L; k++) {
        net->W[k] = p;
        p += net->w[k - 1] * net->w[k];
        net->WT[k] = p;
        p += net->w[k - 1] * net->w[k];
        net->b[k] = p;
        p += net->w[k];
    }
    net->woT = p;
    p += 3 * net->w[net->L - 1];
    net->bo = p;
    net->tape_floats = 3 + sumw - net->w[0] + 3; /* layer 0 is recomputed from y by the backward */
    net->mirror = meta[3 + 2 * net->L];
    if (net->mirror < -1 || net->mirror > 2) return -4;
    net->slots = net->mirror >= 0 ? 2 : 1;
    return 0;
}

/* Reflect the mirror axis of a tile of 3-vectors in place. */
static void reflect(const Net *net, float *v) {
    for (int p = 0; p < TILE; p++) v[3 * p + net->mirror] = -v[3 * p + net->mirror];
}

/* ------------------------------------------------------------------------------------------------ forward
 * One dense layer over a tile: out[p][j] = act(init_j(p) + sum_i in[p][i] W[i][j]) where init is the layer's
 * bias, or for an input-fed layer its latent context lat[j] plus the x part sum_c x[p][c] wx[c][off + j].
 * in may be NULL (layer 0: only the init). PB points by NV vectors of outputs per block keep the
 * accumulators in registers and load each weight vector once per PB points.
 */
#define DENSE_BLOCK(NV)                                                                                    \
    for (int p = 0; p < TILE; p += PB) {                                                                   \
        vf acc[PB][NV];                                                                                     \
        for (int v = 0; v < NV; v++) {                                                                     \
            vf i0 = ld(init + jb + VL * v);                                                                \
            for (int q = 0; q < PB; q++) acc[q][v] = i0;                                                    \
        }                                                                                                  \
        if (x) {                                                                                           \
            for (int c = 0; c < 3; c++)                                                                    \
                for (int v = 0; v < NV; v++) {                                                             \
                    vf wv = ld(wxc + c * S + jb + VL * v);                                                 \
                    for (int q = 0; q < PB; q++) acc[q][v] += x[(p + q) * 3 + c] * wv;                      \
                }                                                                                          \
        }                                                                                                  \
        for (int i = 0; i < wi; i++) {                                                                     \
            vf wv[NV];                                                                                     \
            for (int v = 0; v < NV; v++) wv[v] = ld(W + i * wo + jb + VL * v);                             \
            for (int q = 0; q < PB; q++) {                                                                  \
                float a = in[(p + q) * wi + i];                                                            \
                for (int v = 0; v < NV; v++) acc[q][v] += a * wv[v];                                       \
            }                                                                                              \
        }                                                                                                  \
        for (int q = 0; q < PB; q++)                                                                        \
            for (int v = 0; v < NV; v++) st(out + (p + q) * wo + jb + VL * v, act_fwd(acc[q][v], act));   \
    }

static inline __attribute__((always_inline)) void dense_fwd_as(int wi, int wo, const float *in, const float *W,
                                                              const float *init, const float *x, const float *wxc,
                                                              int S, float *out, const int act) {
    int jb = 0;
    for (; jb + NB * VL <= wo; jb += NB * VL) { DENSE_BLOCK(NB) }
    for (; jb < wo; jb += VL) { DENSE_BLOCK(1) }
}

/* The same, compiled once per activation (the activation a constant of each copy, not a test per vector). */
static void dense_fwd(int wi, int wo, const float *in, const float *W, const float *init, const float *x,
                      const float *wxc, int S, float *out, int act) {
    if (act == ACT_ELU)
        dense_fwd_as(wi, wo, in, W, init, x, wxc, S, out, ACT_ELU);
    else if (act == ACT_RELU)
        dense_fwd_as(wi, wo, in, W, init, x, wxc, S, out, ACT_RELU);
    else
        dense_fwd_as(wi, wo, in, W, init, x, wxc, S, out, ACT_LEAKY);
}

/* out[p][c] += sum_j A[p][j] W[c][j] over the tile (A (TILE, w); the 3 rows of W `stride` floats apart): two
 * points at a time, so that six dot products run side by side instead of one chain after another. */
static void dot3(int w, const float *A, const float *W, int stride, float *out) {
    for (int p = 0; p < TILE; p += 2) {
        vf s[2][3] = {{splat(0.0f), splat(0.0f), splat(0.0f)}, {splat(0.0f), splat(0.0f), splat(0.0f)}};
        for (int j = 0; j < w; j += VL) {
            vf w0 = ld(W + j), w1 = ld(W + stride + j), w2 = ld(W + 2 * stride + j);
            for (int q = 0; q < 2; q++) {
                vf a = ld(A + (p + q) * w + j);
                s[q][0] += a * w0;
                s[q][1] += a * w1;
                s[q][2] += a * w2;
            }
        }
        for (int q = 0; q < 2; q++)
            for (int c = 0; c < 3; c++) out[(p + q) * 3 + c] += hsum(s[q][c]);
    }
}

/* The flow's raw output g = h_L W_o + b_o for the tile (3 per point); hL (TILE, wL). */
static void output_fwd(const Net *net, const float *hL, float *g) {
    int wL = net->w[net->L - 1];
    for (int p = 0; p < TILE; p++)
        for (int c = 0; c < 3; c++) g[p * 3 + c] = net->bo[c];
    dot3(wL, hL, net->woT, wL, g);
}

/* Evaluate the MLP on a tile at latent context lat (S): activations into h[k] (TILE, w_k), raw output g. */
static void mlp_fwd(const Net *net, const float *x, const float *lat, float **h, float *g) {
    for (int k = 0; k < net->L; k++) {
        int fed = net->fed[k] >= 0;
        const float *init = fed ? lat + net->fed[k] : net->b[k];
        dense_fwd(k ? net->w[k - 1] : 0, net->w[k], k ? h[k - 1] : NULL, k ? net->W[k] : NULL, init,
                  fed ? x : NULL, fed ? net->wx + net->fed[k] : NULL, net->S, h[k], net->act);
    }
    output_fwd(net, h[net->L - 1], g);
}

/* Per-tile state of one evaluation: where its tape lives. */
typedef struct {
    float *y;      /* stage input (TILE, 3) */
    float *h[MAX_LAYERS];
    float *g;      /* raw MLP output (TILE, 3) */
} Eval;

static void eval_bind(const Net *net, float *base, float *h0, Eval *e) {
    e->y = base;
    e->h[0] = h0;
    float *p = base + 3 * TILE;
    for (int k = 1; k < net->L; k++) {
        e->h[k] = p;
        p += TILE * net->w[k];
    }
    e->g = p;
}

static void context_at(const Net *net, const float *a, const float *d, float t, float *lat) {
    for (int j = 0; j < net->S; j++) lat[j] = a[j] + t * d[j];
}

/* Ask for the tape slots of stage `idx` to be brought into the cache (a hint; no fault if it is wrong). */
static void prefetch_slot(const Net *net, const float *tape, size_t idx) {
    size_t n = (size_t)net->slots * net->tape_floats * TILE;
    const float *p = tape + idx * n;
    for (size_t i = 0; i < n; i += 16) __builtin_prefetch(p + i, 0, 3);
}

/* Bind the tape slots of stage `idx` (slot 0: the MLP at y; slot 1 with a mirror: at Ry). */
static void stage_bind(const Net *net, float *tape, size_t idx, float *h0, Eval *e) {
    for (int m = 0; m < net->slots; m++)
        eval_bind(net, tape + (idx * net->slots + m) * net->tape_floats * TILE, h0, &e[m]);
}

/* Layer 0's activations of an evaluation, again from its stage input: the tape does not keep them (they are
 * 3 products per output from y and the latent context, cheaper to recompute than to read back). */
static void first_layer(const Net *net, Eval *e, const float *lat) {
    int off = net->fed[0];
    dense_fwd(0, net->w[0], NULL, NULL, lat + off, e->y, net->wx + off, net->S, e->h[0], net->act);
}

/* The field at a stage from its slots' raw outputs: g, or (g0 + R g1) / 2 with a mirror. */
static void stage_field(const Net *net, const Eval *e, float *out) {
    memcpy(out, e[0].g, sizeof(float) * TILE * 3);
    if (net->slots == 2) {
        float r[TILE * 3];
        memcpy(r, e[1].g, sizeof r);
        reflect(net, r);
        for (int i = 0; i < TILE * 3; i++) out[i] = 0.5f * (out[i] + r[i]);
    }
}

/* Integrate one tile (TILE points of one row) through the leg. With `tape` (4 steps x slots evaluations of
 * tape_floats * TILE floats each), every evaluation's state is kept for the backward sweep. */
static void tile_solve(const Net *net, const float *a, const float *d, float s, const float *grid, int steps,
                       float *y, float *tape, float *scratch, float *lat, float *h0) {
    Eval e[2] = {{0}};
    float k[4][TILE * 3], yin[TILE * 3], f[TILE * 3];
    for (int n = 0; n < steps; n++) {
        float t0 = grid[n], t1 = grid[n + 1], dt = t1 - t0;
        const float third = 1.0f / 3.0f, two_thirds = 2.0f / 3.0f;
        float ts[4] = {t0, t0 + dt * third, t0 + dt * two_thirds, t1};
        for (int st_ = 0; st_ < 4; st_++) {
            for (int i = 0; i < TILE * 3; i++) {
                float v = y[i];
                if (st_ == 1) v = y[i] + dt * k[0][i] * third;
                if (st_ == 2) v = y[i] + dt * (k[1][i] - k[0][i] * third);
                if (st_ == 3) v = y[i] + dt * (k[0][i] - k[1][i] + k[2][i]);
                yin[i] = v;
            }
            stage_bind(net, tape ? tape : scratch, tape ? (size_t)(4 * n + st_) : 0, h0, e);
            context_at(net, a, d, ts[st_], lat);
            for (int m = 0; m < net->slots; m++) {
                memcpy(e[m].y, yin, sizeof yin);
                if (m) reflect(net, e[m].y);
                mlp_fwd(net, e[m].y, lat, e[m].h, e[m].g);
            }
            stage_field(net, e, f);
            for (int i = 0; i < TILE * 3; i++) k[st_][i] = f[i] * s;
        }
        for (int i = 0; i < TILE * 3; i++) y[i] = y[i] + (k[0][i] + 3.0f * (k[1][i] + k[2][i]) + k[3][i]) * dt * 0.125f;
    }
}

static int tile_count(int N) { return (N + TILE - 1) / TILE; }

/* Copy tile `t` of the (B, N, 3) array into buf (TILE, 3), padding a short last tile with its last point. */
static int tile_load(const float *x, int N, int tile, float *buf, int *row) {
    int per_row = tile_count(N);
    *row = tile / per_row;
    int p0 = (tile % per_row) * TILE, n = N - p0 < TILE ? N - p0 : TILE;
    const float *src = x + ((size_t)*row * N + p0) * 3;
    memcpy(buf, src, sizeof(float) * 3 * n);
    for (int p = n; p < TILE; p++) memcpy(buf + 3 * p, src + 3 * (n - 1), sizeof(float) * 3);
    return n;
}

static void tile_store(float *x, int N, int tile, const float *buf, int n) {
    int per_row = tile_count(N), row = tile / per_row, p0 = (tile % per_row) * TILE;
    memcpy(x + ((size_t)row * N + p0) * 3, buf, sizeof(float) * 3 * n);
}

static float *scratch_alloc(const Net *net, int with_tape, int steps) {
    size_t per_stage = (size_t)net->tape_floats * TILE * net->slots;
    size_t n = per_stage * (with_tape ? 4 * (size_t)steps : 1) + 2 * (size_t)net->S + (size_t)TILE * net->w[0] + 64;
    return (float *)aligned_alloc(64, ((n * sizeof(float) + 63) / 64) * 64);
}

/* Floats of one tile's tape: every evaluation of the leg (4 stages x steps x slots), tape_floats * TILE each. */
static size_t tile_tape(const Net *net, int steps) {
    return (size_t)net->tape_floats * TILE * net->slots * 4 * (size_t)steps;
}

/* Forward leg for tiles [tile_lo, tile_hi) of the B * ceil(N / TILE) tiles. With `tapes` (tape_size floats
 * per tile, tile t's at t * tape_size), every evaluation's state is kept there for leg_backward, which then
 * need not solve the leg again. Returns 0, or < 0 on bad meta or no memory. */
int leg_forward(const int32_t *meta, const float *params, int B, int N, const float *x, float *out,
                const float *ctx_a, const float *ctx_d, const float *scale, const float *grid, int steps,
                float *tapes, int tile_lo, int tile_hi) {
    Net net;
    int rc = net_init(&net, meta, params);
    if (rc) return rc;
    (void)B;
    float *scratch = scratch_alloc(&net, 0, steps);
    if (!scratch) return -10;
    float *lat = scratch + (size_t)net.tape_floats * TILE * net.slots;
    float y[TILE * 3];
    for (int tile = tile_lo; tile < tile_hi; tile++) {
        int row, n = tile_load(x, N, tile, y, &row);
        float *tape = tapes ? tapes + (size_t)tile * tile_tape(&net, steps) : NULL;
        tile_solve(&net, ctx_a + (size_t)row * net.S, ctx_d + (size_t)row * net.S, scale[row], grid, steps, y,
                   tape, scratch, lat, lat + 2 * net.S);
        tile_store(out, N, tile, y, n);
    }
    free(scratch);
    return 0;
}

/* ----------------------------------------------------------------------------------------------- backward
 * gW[i][j] += sum_p in[p][i] gpre[p][j]: RB rows of gW by NV vectors held in registers over the tile.
 */
#define WGRAD_BLOCK(NV)                                                                                   \
    for (int i = 0; i < wi; i += RB) {                                                                     \
        vf acc[RB][NV];                                                                                    \
        for (int r = 0; r < RB; r++)                                                                       \
            for (int v = 0; v < NV; v++) acc[r][v] = ld(gW + (i + r) * wo + jb + VL * v);                 \
        for (int p = 0; p < TILE; p++) {                                                                  \
            vf gv[NV];                                                                                    \
            for (int v = 0; v < NV; v++) gv[v] = ld(gpre + p * wo + jb + VL * v);                         \
            for (int r = 0; r < RB; r++) {                                                                 \
                float a = in[p * wi + i + r];                                                             \
                for (int v = 0; v < NV; v++) acc[r][v] += a * gv[v];                                      \
            }                                                                                             \
        }                                                                                                 \
        for (int r = 0; r < RB; r++)                                                                       \
            for (int v = 0; v < NV; v++) st(gW + (i + r) * wo + jb + VL * v, acc[r][v]);                  \
    }

static void weight_grad(int wi, int wo, const float *in, const float *gpre, float *gW) {
    int jb = 0;
    for (; jb + NB * VL <= wo; jb += NB * VL) { WGRAD_BLOCK(NB) }
    for (; jb < wo; jb += VL) { WGRAD_BLOCK(1) }
}

/* gin[p][i] = act'(hin[p][i]) * sum_j gpre[p][j] W[i][j]  (= sum_j gpre[p][j] WT[j][i]), the same blocked
 * product as the forward with WT, and the derivative of the previous layer's activation applied on store. */
#define BACK_BLOCK(NV)                                                                                    \
    for (int p = 0; p < TILE; p += PB) {                                                                   \
        vf acc[PB][NV];                                                                                    \
        for (int q = 0; q < PB; q++)                                                                       \
            for (int v = 0; v < NV; v++) acc[q][v] = splat(0.0f);                                         \
        for (int j = 0; j < wo; j++) {                                                                    \
            vf wv[NV];                                                                                    \
            for (int v = 0; v < NV; v++) wv[v] = ld(WT + j * wi + ib + VL * v);                           \
            for (int q = 0; q < PB; q++) {                                                                 \
                float a = gpre[(p + q) * wo + j];                                                         \
                for (int v = 0; v < NV; v++) acc[q][v] += a * wv[v];                                      \
            }                                                                                             \
        }                                                                                                 \
        for (int q = 0; q < PB; q++)                                                                       \
            for (int v = 0; v < NV; v++) {                                                                \
                int o = (p + q) * wi + ib + VL * v;                                                       \
                st(gin + o, acc[q][v] * act_grad(ld(hin + o), act));                                     \
            }                                                                                             \
    }

static void back_input(int wi, int wo, const float *gpre, const float *WT, const float *hin, float *gin, int act) {
    int ib = 0;
    for (; ib + NB * VL <= wi; ib += NB * VL) { BACK_BLOCK(NB) }
    for (; ib < wi; ib += VL) { BACK_BLOCK(1) }
}

/* acc[c][j] += sum_p a[p][c] B[p][j] over the tile (a (TILE, 3), B (TILE, w); the rows of acc `stride` floats
 * apart): the 3-row weight gradients (the output layer's, and the x part of an input-fed layer's), NB vectors
 * of j at a time so that 3 NB sums run side by side. */
#define GRAD3_BLOCK(NV)                                                                                    \
    {                                                                                                      \
        vf s[3][NV];                                                                                       \
        for (int c = 0; c < 3; c++)                                                                        \
            for (int v = 0; v < NV; v++) s[c][v] = ld(acc + c * stride + jb + VL * v);                     \
        for (int p = 0; p < TILE; p++) {                                                                   \
            vf b[NV];                                                                                      \
            for (int v = 0; v < NV; v++) b[v] = ld(B + p * w + jb + VL * v);                               \
            for (int c = 0; c < 3; c++) {                                                                  \
                float x = a[p * 3 + c];                                                                    \
                for (int v = 0; v < NV; v++) s[c][v] += x * b[v];                                          \
            }                                                                                              \
        }                                                                                                  \
        for (int c = 0; c < 3; c++)                                                                        \
            for (int v = 0; v < NV; v++) st(acc + c * stride + jb + VL * v, s[c][v]);                      \
    }

static void grad3(int w, const float *a, const float *B, float *acc, int stride) {
    int jb = 0;
    for (; jb + NB * VL <= w; jb += NB * VL) GRAD3_BLOCK(NB)
    for (; jb < w; jb += VL) GRAD3_BLOCK(1)
}

/* Column sums over the tile: acc[j] += sum_p gpre[p][j]. */
static void colsum(int w, const float *gpre, float *acc) {
    for (int j = 0; j < w; j += VL) {
        vf s = ld(acc + j);
        for (int p = 0; p < TILE; p++) s += ld(gpre + p * w + j);
        st(acc + j, s);
    }
}

/* VJP of one MLP evaluation g(y, lat) given gg (TILE, 3) = dL/dg. Adds dL/dy to gy, parameter grads to
 * grads, dL/dlat to glat (S). gbufA, gbufB: scratch of TILE * max width floats each. */
static void mlp_vjp(const Net *net, const Eval *e, const float *gg, float *gy, float *grads, float *glat,
                    float *gbufA, float *gbufB) {
    int L = net->L, wL = net->w[L - 1], S = net->S;
    /* grads layout pointers */
    float *gwx = grads, *p = grads + 3 * S;
    float *gW[MAX_LAYERS], *gb[MAX_LAYERS];
    for (int k = 1; k < L; k++) {
        gW[k] = p;
        p += net->w[k - 1] * net->w[k];
        gb[k] = p;
        p += net->w[k];
    }
    float *gwoT = p, *gbo = p + 3 * wL;

    /* output layer */
    for (int c = 0; c < 3; c++) {
        float sb = 0.0f;
        for (int q = 0; q < TILE; q++) sb += gg[q * 3 + c];
        gbo[c] += sb;
    }
    grad3(wL, gg, e->h[L - 1], gwoT, wL);
    float *gpre = gbufA, *gnext = gbufB;
    for (int q = 0; q < TILE; q++)
        for (int j = 0; j < wL; j += VL) {
            vf acc = gg[q * 3] * ld(net->woT + j) + gg[q * 3 + 1] * ld(net->woT + wL + j) +
                     gg[q * 3 + 2] * ld(net->woT + 2 * wL + j);
            int o = q * wL + j;
            st(gpre + o, acc * act_grad(ld(e->h[L - 1] + o), net->act));
        }
    /* hidden layers, top down: gpre holds dL/dpre_k */
    for (int k = L - 1; k >= 0; k--) {
        int w = net->w[k];
        if (net->fed[k] >= 0) {
            int off = net->fed[k];
            colsum(w, gpre, glat + off);
            grad3(w, e->y, gpre, gwx + off, S);
            dot3(w, gpre, net->wx + off, S, gy);
        } else {
            colsum(w, gpre, gb[k]);
        }
        if (k == 0) break;
        weight_grad(net->w[k - 1], w, e->h[k - 1], gpre, gW[k]);
        back_input(net->w[k - 1], w, gpre, net->WT[k], e->h[k - 1], gnext, net->act);
        float *tmp = gpre;
        gpre = gnext;
        gnext = tmp;
    }
}

/* Backward leg for tiles [tile_lo, tile_hi): given gout = dL/d(out) (B, N, 3), writes dL/dx into gx (B, N, 3)
 * for those tiles and ADDS parameter gradients into grads, dL/dctx_a and dL/dctx_d into ga, gd (B, S), and
 * dL/dscale into gscale (B). */
int leg_backward(const int32_t *meta, const float *params, int B, int N, const float *x, const float *gout,
                 float *gx, const float *ctx_a, const float *ctx_d, const float *scale, const float *grid, int steps,
                 float *tapes, float *grads, float *ga, float *gd, float *gscale, int tile_lo, int tile_hi) {
    Net net;
    int rc = net_init(&net, meta, params);
    if (rc) return rc;
    (void)B;
    int wmax = 0;
    for (int k = 0; k < net.L; k++) wmax = net.w[k] > wmax ? net.w[k] : wmax;
    float *own = scratch_alloc(&net, tapes == NULL, steps); /* a tape of its own, unless the forward's is kept */
    float *gbuf = (float *)aligned_alloc(64, sizeof(float) * (2 * TILE * wmax + 2 * net.S + 64));
    if (!own || !gbuf) {
        free(own);
        free(gbuf);
        return -10;
    }
    float *lat = own + (tapes ? (size_t)net.tape_floats * TILE * net.slots : tile_tape(&net, steps));
    float *glat = gbuf + 2 * TILE * wmax;
    float y[TILE * 3], G[TILE * 3], gk[TILE * 3], a[4][TILE * 3];
    for (int tile = tile_lo; tile < tile_hi; tile++) {
        int row, n = tile_load(x, N, tile, y, &row);
        const float *ra = ctx_a + (size_t)row * net.S, *rd = ctx_d + (size_t)row * net.S;
        float s = scale[row], gs = 0.0f, *tape = own;
        if (tapes)
            tape = tapes + (size_t)tile * tile_tape(&net, steps);
        else
            tile_solve(&net, ra, rd, s, grid, steps, y, tape, NULL, lat, lat + 2 * net.S);
        /* dL/dy at the end of the leg; padded points get zero so they contribute nothing */
        int per_row = tile_count(N), p0 = (tile % per_row) * TILE;
        memset(G, 0, sizeof G);
        memcpy(G, gout + ((size_t)row * N + p0) * 3, sizeof(float) * 3 * n);
        memset(glat, 0, sizeof(float) * 2 * net.S);
        float *glat_d = glat + net.S;
        for (int step = steps - 1; step >= 0; step--) {
            float t0 = grid[step], t1 = grid[step + 1], dt = t1 - t0, c = dt * 0.125f;
            const float third = 1.0f / 3.0f, two_thirds = 2.0f / 3.0f;
            float ts[4] = {t0, t0 + dt * third, t0 + dt * two_thirds, t1};
            for (int stage = 3; stage >= 0; stage--) {
                for (int i = 0; i < TILE * 3; i++) {
                    float v;
                    if (stage == 3) v = c * G[i];
                    else if (stage == 2) v = 3.0f * c * G[i] + dt * a[3][i];
                    else if (stage == 1) v = 3.0f * c * G[i] + dt * (a[2][i] - a[3][i]);
                    else v = c * G[i] + dt * (a[3][i] - a[2][i] * third + a[1][i] * third);
                    gk[i] = v;
                    a[stage][i] = 0.0f;
                }
                Eval e[2] = {{0}};
                size_t idx = (size_t)(4 * step + stage);
                stage_bind(&net, tape, idx, lat + 2 * net.S, e);
                context_at(&net, ra, rd, ts[stage], lat);
                if (tapes && idx > 0) /* the kept tape comes from memory: fetch the next stage while this one runs */
                    prefetch_slot(&net, tape, idx - 1);
                /* k = s f: dL/ds = sum gk . f; dL/dg = s gk (the MLP at y), and with a mirror s gk / 2 at y
                 * and R (s gk / 2) at Ry, whose input gradient is reflected back. */
                float f[TILE * 3], gg[TILE * 3], gm[TILE * 3];
                stage_field(&net, e, f);
                float half = net.slots == 2 ? 0.5f : 1.0f;
                for (int i = 0; i < TILE * 3; i++) {
                    gs += gk[i] * f[i];
                    gg[i] = gk[i] * s * half;
                }
                float *gl = glat_d; /* dL/dlat of this evaluation, then split into a and t * d parts */
                memset(gl, 0, sizeof(float) * net.S);
                first_layer(&net, &e[0], lat);
                mlp_vjp(&net, &e[0], gg, a[stage], grads, gl, gbuf, gbuf + TILE * wmax);
                if (net.slots == 2) {
                    reflect(&net, gg);
                    memset(gm, 0, sizeof gm);
                    first_layer(&net, &e[1], lat);
                    mlp_vjp(&net, &e[1], gg, gm, grads, gl, gbuf, gbuf + TILE * wmax);
                    reflect(&net, gm);
                    for (int i = 0; i < TILE * 3; i++) a[stage][i] += gm[i];
                }
                float t = ts[stage];
                for (int j = 0; j < net.S; j++) {
                    glat[j] += gl[j];
                    gd[(size_t)row * net.S + j] += t * gl[j];
                }
            }
            for (int i = 0; i < TILE * 3; i++) G[i] += a[0][i] + a[1][i] + a[2][i] + a[3][i];
        }
        for (int j = 0; j < net.S; j++) ga[(size_t)row * net.S + j] += glat[j];
        gscale[row] += gs;
        tile_store(gx, N, tile, G, n);
    }
    free(own);
    free(gbuf);
    return 0;
}

/* Floats of one tile's tape for a leg of `steps` steps (for the Python side, which allocates the tapes). */
int64_t tape_size(const int32_t *meta, int steps) {
    Net net;
    static const float none[1];
    if (net_init(&net, meta, none)) return -1;
    return (int64_t)tile_tape(&net, steps);
}

/* The build's shape (for the Python side: it splits the work in tiles of TILE points): VL, TILE, PB, NB, RB. */
int engine_info(int32_t *out) {
    out[0] = VL;
    out[1] = TILE;
    out[2] = PB;
    out[3] = NB;
    out[4] = RB;
    return 0;
}

/* Size in floats of the params and grads buffers for meta (for the Python side's checks). */
int buffer_sizes(const int32_t *meta, int64_t *n_params, int64_t *n_grads) {
    int L = meta[0], S = meta[1];
    if (L < 1 || L > MAX_LAYERS) return -1;
    int64_t np = 3 * (int64_t)S, ng = 3 * (int64_t)S;
    for (int k = 1; k < L; k++) {
        int64_t wi = meta[3 + k - 1], wo = meta[3 + k];
        np += 2 * wi * wo + wo;
        ng += wi * wo + wo;
    }
    int64_t wL = meta[3 + L - 1];
    np += 3 * wL + 3;
    ng += 3 * wL + 3;
    *n_params = np;
    *n_grads = ng;
    return 0;
}

/* ------------------------------------------------------------------------------------ nearest neighbours
 * For rows [row_lo, row_hi) of a (B, Na, 3) and b (B, Nb, 3): ia[r][i] = argmin_j |a_i - b_j|, and
 * ib[r][j] = argmin_i |a_i - b_j|, both from one pass over the Na x Nb squared distances (first index on
 * ties, as torch.argmin). The Chamfer loss needs only these indices (the distances are then gathered with
 * gradients in torch); this replaces a (B, Na, Nb) distance tensor and two argmin passes over it.
 */
int nearest_both(int B, int Na, int Nb, const float *a, const float *b, int64_t *ia, int64_t *ib, int row_lo,
                 int row_hi) {
    (void)B;
    int nbv = (Nb + VL - 1) / VL * VL;
    float *buf = (float *)aligned_alloc(64, sizeof(float) * 6 * (size_t)nbv);
    if (!buf) return -10;
    float *bx = buf, *by = bx + nbv, *bz = by + nbv, *bn = bz + nbv, *cmin = bn + nbv;
    int32_t *carg = (int32_t *)(cmin + nbv);
    for (int r = row_lo; r < row_hi; r++) {
        const float *ar = a + (size_t)r * Na * 3, *br = b + (size_t)r * Nb * 3;
        for (int j = 0; j < nbv; j++) {
            int jj = j < Nb ? j : Nb - 1;
            bx[j] = br[3 * jj];
            by[j] = br[3 * jj + 1];
            bz[j] = br[3 * jj + 2];
            /* padded lanes get +inf so they never win a row minimum; their column entries are ignored */
            bn[j] = j < Nb ? bx[j] * bx[j] + by[j] * by[j] + bz[j] * bz[j] : __builtin_inff();
            cmin[j] = __builtin_inff();
            carg[j] = 0;
        }
        for (int i = 0; i < Na; i++) {
            float x = ar[3 * i], y = ar[3 * i + 1], z = ar[3 * i + 2], an = x * x + y * y + z * z;
            vf x2 = splat(-2.0f * x), y2 = splat(-2.0f * y), z2 = splat(-2.0f * z), anv = splat(an);
            vf best = splat(__builtin_inff());
            vi barg = (vi){0}, lane;
            for (int l = 0; l < VL; l++) lane[l] = l;
            vi iv = (vi){0} + i;
            for (int j = 0; j < nbv; j += VL) {
                vf d = ld(bn + j) + x2 * ld(bx + j) + y2 * ld(by + j) + z2 * ld(bz + j); /* |b|^2 - 2 a.b */
                vi jv = lane + j;
                vi better = d < best;
                best = vselect(better, d, best);
                barg = (barg & ~better) | (jv & better);
                vf dc = d + anv; /* the full squared distance, for the column minima */
                vf cm = ld(cmin + j);
                vi cbetter = dc < cm;
                st(cmin + j, vselect(cbetter, dc, cm));
                vi ca;
                memcpy(&ca, carg + j, sizeof ca);
                ca = (ca & ~cbetter) | (iv & cbetter);
                memcpy(carg + j, &ca, sizeof ca);
            }
            float bv = best[0];
            int32_t bj = barg[0];
            for (int l = 1; l < VL; l++)
                if (best[l] < bv || (best[l] == bv && barg[l] < bj)) {
                    bv = best[l];
                    bj = barg[l];
                }
            ia[(size_t)r * Na + i] = bj;
        }
        for (int j = 0; j < Nb; j++) ib[(size_t)r * Nb + j] = carg[j];
    }
    free(buf);
    return 0;
}
