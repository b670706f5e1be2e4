/* CMG-Net's native CPU kernels, built and loaded by native.py, each documented where it is defined:
 * cmg_knn (patch kNN), cmg_gather_add_max (a stage's local max over k), cmg_affine_relu (BN + ReLU
 * + bf16 cast), cmg_edge_block (an LFE block's per-edge pipeline), cmg_max_mid (max over points),
 * cmg_max_dist (feature radii), cmg_scaled_offsets (a stage's scaled neighbour offsets), cmg_sheet_knn
 * (geodesic patches).
 *
 * cmg_knn: exact k nearest neighbours inside each patch of a batch (the graph layers).
 * pt: (B, 3, N) float32 contiguous (coordinates of each patch as three rows). For query row
 * r = b*m + i (patch b, point i < m), the k nearest of the candidates j < n by squared Euclidean
 * distance are written to out[r*k ... r*k + k) as int64 indices into the patch, nearest first,
 * ties by smaller index. include_self != 0: i is rank 0 (even among duplicates of i); otherwise
 * i is not a candidate. NaN distances count as +inf. Caller guarantees 1 <= k <= KMAX,
 * n <= NMAX, m <= n, and k <= n (k <= n - 1 without self).
 *
 * Per row: one vectorised pass of distances; a threshold tau with k <= #{d <= tau} <= k + slack,
 * found by counting passes from the previous row's k-th distance (neighbouring rows of a patch
 * have similar spacing), by interpolation between a low and a high bracket; the indices with
 * d <= tau compacted; each of those few ranked by counting the others (distance, then index),
 * and written to its rank if below k.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#define KMAX 256
#define NMAX 4096  /* per-row buffers live on the stack: 64 KB per thread */

int cmg_knn_max_k(void) { return KMAX; }
int cmg_knn_max_n(void) { return NMAX; }

static int64_t count_le(const float *d, int64_t n, float tau) {
    int32_t c = 0;
    for (int64_t j = 0; j < n; ++j) c += d[j] <= tau;
    return c;
}

/* Smallest tau found (up to 48 steps) with count_le(tau) >= k, ideally <= k + slack. */
static float threshold(const float *d, int64_t n, int64_t k, int64_t slack, float guess) {
    float lo = 0.0f, hi = INFINITY;      /* invariant: count(lo) < k (or lo = 0 unchecked), count(hi) >= k */
    int64_t c_lo = 0, c_hi = n;
    float tau = guess;
    if (!(tau > 0.0f && isfinite(tau))) {  /* no usable guess: the largest of the first k + slack + 1 */
        tau = 0.0f;
        for (int64_t j = 0; j < n && j <= k + slack; ++j) tau = d[j] > tau ? d[j] : tau;
        if (!(tau > 0.0f)) tau = INFINITY;
    }
    for (int it = 0; it < 48 && tau < INFINITY; ++it) {
        const int64_t c = count_le(d, n, tau);
        if (c < k) {
            lo = tau; c_lo = c;
        } else {
            hi = tau; c_hi = c;
            if (c <= k + slack) break;
        }
        float next;
        if (hi == INFINITY) {
            next = lo > 0.0f ? 4.0f * lo : 1e-30f;
        } else {  /* secant on count(tau), clamped inside the bracket; bisection if it stalls */
            const float target = (float)k + 0.5f * (float)slack;
            next = lo + (hi - lo) * (target - (float)c_lo) / (float)(c_hi - c_lo);
            if (!(next > lo && next < hi) || it % 3 == 2) next = 0.5f * (lo + hi);
        }
        if (!(next > lo && next != hi)) break;  /* bracket exhausted (ties at hi) */
        tau = next;
    }
    return hi;
}

static void knn_rows(const float *pt, int64_t N, int64_t m, int64_t n, int64_t k, int include_self,
                     int64_t row0, int64_t row1, int64_t *out) {
    float dist[NMAX] __attribute__((aligned(64)));
    float cd[NMAX];
    int64_t ci[NMAX];
    const int64_t slack = k / 8 + 2;
    float guess = -1.0f;
    for (int64_t row = row0; row < row1; ++row) {
        const int64_t b = row / m, i = row % m;
        const float *x = pt + b * N * 3, *y = x + N, *z = y + N;
        const float qx = x[i], qy = y[i], qz = z[i];
        for (int64_t j = 0; j < n; ++j) {
            const float dx = x[j] - qx, dy = y[j] - qy, dz = z[j] - qz;
            const float dd = dx * dx + dy * dy + dz * dz;
            dist[j] = dd == dd ? dd : INFINITY;
        }
        dist[i] = include_self ? -1.0f : NAN;  /* NaN: never <= tau, so never a candidate */
        const float tau = threshold(dist, n, k, slack, guess);
        int64_t c = 0;
        for (int64_t j = 0; j < n; ++j) {
            cd[c] = dist[j];
            ci[c] = j;
            c += dist[j] <= tau;
        }
        int64_t *o = out + row * k;
        float kth;
        if (c <= 2 * k + slack) {  /* rank by counting (c is about k): branch-free, vectorised */
            kth = 0.0f;
            for (int64_t a = 0; a < c; ++a) {
                const float da = cd[a];
                int32_t rank = 0;
                for (int64_t bb = 0; bb < c; ++bb) rank += (cd[bb] < da) | ((cd[bb] == da) & (bb < a));
                if (rank < k) o[rank] = ci[a];
                if (rank == k - 1) kth = da;
            }
        } else {  /* many ties at tau (duplicates, grids): insertion into the best k, O(c) when tied */
            int64_t filled = 0;
            for (int64_t a = 0; a < c; ++a) {
                const float da = cd[a];
                const int64_t ia = ci[a];
                if (filled == k && !(da < cd[k - 1])) continue;
                int64_t pos = filled < k ? filled++ : k - 1;
                while (pos > 0 && cd[pos - 1] > da) {  /* cd/ci[0..k) reused as the best list */
                    cd[pos] = cd[pos - 1];
                    ci[pos] = ci[pos - 1];
                    --pos;
                }
                cd[pos] = da;
                ci[pos] = ia;
            }
            for (int64_t r = 0; r < k; ++r) o[r] = ci[r];
            kth = cd[k - 1];
        }
        guess = kth > 0.0f ? 1.1f * kth : -1.0f;
    }
}

/* All B*m rows on `threads` OpenMP threads (built with -fopenmp; loaded after PyTorch, the library
 * binds to PyTorch's own libgomp, so these are PyTorch's worker threads, not a second pool). */
void cmg_knn(const float *pt, int64_t B, int64_t N, int64_t m, int64_t n, int64_t k, int include_self,
             int threads, int64_t *out) {
    const int64_t rows = B * m;
    const int64_t parts = threads > 1 ? threads : 1;
#pragma omp parallel for num_threads(parts) schedule(static, 1) if (parts > 1)
    for (int64_t t = 0; t < parts; ++t)
        knn_rows(pt, N, m, n, k, include_self, rows * t / parts, rows * (t + 1) / parts, out);
}

/* top (R, C) = max over j < k of ( q[row(r, j), :] + sum_t d[r, j, t] * w[t, :] ), in float32.
 *
 * The local term of a hierarchy stage with every per-centre part moved past the max
 * (network.HierarchicalStage._local_chunked). q (L, C): float32, or bfloat16 when q_bf16 (the
 * autocast output, widened exactly in registers). row(r, j) = nb[r*k + j] (semantic stages: q
 * holds per-point projections, nb (R, k) int64 neighbour rows) or, with nb NULL, r*k + j
 * (geometric stages: q is the (R*k, C) per-edge GEMM output). d (R, k, 3) offsets, w (3, C).
 * Fused, no (R, k, C) edge tensor is written or re-read: the PyTorch form gathers (or takes the
 * GEMM output), accumulates the offsets' term in place and reduces over k, three passes. Rows on
 * `threads` OpenMP threads. */
static inline float bf16_to_f32(uint16_t h) {
    union { uint32_t u; float f; } v;
    v.u = (uint32_t)h << 16;
    return v.f;
}

#define GATHER_ADD_MAX(LOAD)                                                                       \
    for (int64_t j = 0; j < k; ++j) {                                                              \
        const int64_t e = r * k + j, src = (nb ? nb[e] : e) * C;                                   \
        const float a0 = d[3 * e], a1 = d[3 * e + 1], a2 = d[3 * e + 2];                           \
        if (j == 0) {                                                                              \
            for (int64_t c = 0; c < C; ++c) acc[c] = LOAD(src + c) + a0 * w0[c] + a1 * w1[c] + a2 * w2[c]; \
        } else {                                                                                   \
            for (int64_t c = 0; c < C; ++c) {                                                      \
                const float v = LOAD(src + c) + a0 * w0[c] + a1 * w1[c] + a2 * w2[c];              \
                acc[c] = v > acc[c] ? v : acc[c];                                                  \
            }                                                                                      \
        }                                                                                          \
    }

void cmg_gather_add_max(const void *q, int q_bf16, int64_t C, const int64_t *nb, const float *d,
                        const float *w, int64_t R, int64_t k, int threads, float *top) {
    const float *w0 = w, *w1 = w + C, *w2 = w + 2 * C;
    const float *qf = (const float *)q;
    const uint16_t *qh = (const uint16_t *)q;
#define LOAD_F32(i) qf[i]
#define LOAD_BF16(i) bf16_to_f32(qh[i])
#pragma omp parallel for num_threads(threads > 1 ? threads : 1) schedule(static) if (threads > 1)
    for (int64_t r = 0; r < R; ++r) {
        float *acc = top + r * C;
        if (q_bf16) {
            GATHER_ADD_MAX(LOAD_BF16)
        } else {
            GATHER_ADD_MAX(LOAD_F32)
        }
    }
}

/* out (L, C) = max(x * s + t, 0): an eval BatchNorm's affine, then ReLU, read from float32 or
 * bfloat16 x and written as float32 or bfloat16 (round to nearest even), one pass. t is per
 * channel (C) when group == 0, else per group of `group` consecutive rows ((L / group, C)): a
 * per-centre shift broadcast over its k edges. PyTorch runs it as a broadcast add, addcmul,
 * relu_ and, under bf16 autocast, a cast for the next GEMM, the middle two at float32 width. */
static inline uint16_t f32_to_bf16(float f) {
    union { float f; uint32_t u; } v;
    v.f = f;
    if ((v.u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((v.u >> 16) | 0x40u); /* quiet NaN */
    return (uint16_t)((v.u + 0x7fffu + ((v.u >> 16) & 1u)) >> 16);
}

#define AFFINE_RELU(LOAD, STORE)                                                                   \
    for (int64_t l = 0; l < L; ++l) {                                                              \
        const float *tl = group ? t + ((l0 + l) / group) * C : t;                                  \
        for (int64_t c = 0; c < C; ++c) {                                                          \
            const float v = LOAD(l * C + c) * s[c] + tl[c];                                        \
            STORE(l * C + c, v > 0.0f ? v : 0.0f);                                                 \
        }                                                                                          \
    }
#define XF(i) xf[i]
#define XH(i) bf16_to_f32(xh[i])
#define OF(i, v) (of[i] = (v))
#define OH(i, v) (oh[i] = f32_to_bf16(v))

/* rows [l0, l0 + L) of the whole; the pointers already point at row l0 */
static void affine_relu_rows(const float *xf, const uint16_t *xh, const float *s, const float *t, int64_t group,
                             int64_t l0, int64_t L, int64_t C, float *of, uint16_t *oh) {
    if (xh && oh) { AFFINE_RELU(XH, OH) }
    else if (xh) { AFFINE_RELU(XH, OF) }
    else if (oh) { AFFINE_RELU(XF, OH) }
    else { AFFINE_RELU(XF, OF) }
}

void cmg_affine_relu(const void *x, int x_bf16, const float *s, const float *t, int64_t group, int64_t L,
                     int64_t C, void *out, int out_bf16, int threads) {
    const int64_t parts = threads > 1 ? threads : 1;
    const size_t xb = x_bf16 ? 2 : 4, ob = out_bf16 ? 2 : 4;
#pragma omp parallel for num_threads(parts) schedule(static, 1) if (parts > 1 && L * C >= 65536)
    for (int64_t p = 0; p < parts; ++p) {
        const int64_t l0 = L * p / parts, l1 = L * (p + 1) / parts;
        const char *xp = (const char *)x + (size_t)(l0 * C) * xb;
        char *op = (char *)out + (size_t)(l0 * C) * ob;
        affine_relu_rows(x_bf16 ? NULL : (const float *)xp, x_bf16 ? (const uint16_t *)xp : NULL, s, t, group, l0,
                         l1 - l0, C, out_bf16 ? NULL : (float *)op, out_bf16 ? (uint16_t *)op : NULL);
    }
}

/* One LFE EdgeBlock's per-edge pipeline (network.EdgeBlock._forward_channels_first), fused: for
 * every centre r < L and neighbour j < k (e = nb[r*k + j], a column of proj):
 *   a_0 = act(proj[:, e] + centre[0][:, r]),
 *   a_i = act(W_i · [a_{i-1}, ..., a_0] + centre[i][:, r])      (i = 1 .. nl-1),
 * act = ReLU except for the last layer (identity); out[(nl-1-i)*G + c, r] = max over j of a_i[c]
 * (the order of the PyTorch form's concatenation). proj (G, L), centre (nl, G, L), out (nl*G, L),
 * all float32 channels-first; w packs W_1 (G, G), W_2 (G, 2G), ... row-major, with column blocks
 * for a_{i-1} first. Centres go LANES at a time, one per vector lane, so every layer is G * i*G
 * lane-wide FMAs per neighbour and no per-edge tensor leaves the registers and L1. */
/* centres per vector: the widest vector the compiler targets (GCC lowers wider vector types into
 * slow code: a 16-lane build for AVX2 ran the edge block 9x slower than an 8-lane one) */
#if defined(__AVX512F__)
#define LANES 16
#elif defined(__AVX__)
#define LANES 8
#else
#define LANES 4
#endif
#define GMAX 32  /* stack per thread: 3 * LMAX * GMAX vectors of 64 B = 36 KB */
#define LMAX 6

typedef float vf __attribute__((vector_size(4 * LANES)));   /* one float per centre (lane) */
typedef int32_t vi __attribute__((vector_size(4 * LANES)));

static inline vf relu_v(vf x) { const vf z = {0}; return (vf)((vi)x & (x > z)); }
static inline vf max_v(vf a, vf b) { const vi m = a > b; return (vf)(((vi)a & m) | ((vi)b & ~m)); }

int cmg_edge_block_max_g(void) { return GMAX; }
int cmg_edge_block_max_layers(void) { return LMAX; }

/* One block of LANES centres; G is a compile-time constant in the specialised copies below, so
 * the G output accumulators of a layer stay in registers (independent FMA chains, input channel
 * outermost) instead of one loop-carried chain per output. */
static inline __attribute__((always_inline)) void edge_lanes(
        const float *proj, const float *centre, const float *w, const int64_t *nb, int64_t L, const int64_t G,
        int64_t nl, int64_t k, int64_t r0, float *out) {
    const int64_t nv = L - r0 < LANES ? L - r0 : LANES;
    int64_t rows[LANES];
    for (int64_t l = 0; l < LANES; ++l) rows[l] = r0 + (l < nv ? l : nv - 1);
    vf cen[LMAX][GMAX], act[LMAX][GMAX], best[LMAX][GMAX];
    for (int64_t i = 0; i < nl; ++i)
        for (int64_t c = 0; c < G; ++c) {
            const float *row = centre + (i * G + c) * L;
            for (int64_t l = 0; l < LANES; ++l) {
                cen[i][c][l] = row[rows[l]];
                best[i][c][l] = -INFINITY;
            }
        }
    for (int64_t j = 0; j < k; ++j) {
#if defined(__AVX512F__)
        {  /* proj (G, L) channels-first: one 16-lane gather per channel, the same lane indices for all */
            int32_t s32[LANES];
            for (int64_t l = 0; l < LANES; ++l) s32[l] = (int32_t)nb[rows[l] * k + j];
            const __m512i vidx = _mm512_loadu_si512((const void *)s32);
            for (int64_t c = 0; c < G; ++c) act[0][c] = (vf)_mm512_i32gather_ps(vidx, proj + c * L, 4);
        }
#else
        for (int64_t l = 0; l < LANES; ++l) {
            const int64_t e = nb[rows[l] * k + j];
            for (int64_t c = 0; c < G; ++c) act[0][c][l] = proj[c * L + e];
        }
#endif
        for (int64_t c = 0; c < G; ++c) {
            const vf v = act[0][c] + cen[0][c];
            act[0][c] = nl > 1 ? relu_v(v) : v;
        }
        const float *wi = w;
        for (int64_t i = 1; i < nl; ++i) {
            vf t[GMAX];
            for (int64_t o = 0; o < G; ++o) t[o] = cen[i][o];
            for (int64_t jj = 0; jj < i; ++jj) {
                const vf *a = act[i - 1 - jj];
                for (int64_t c = 0; c < G; ++c) {
                    const vf ac = a[c];
                    const float *wc = wi + jj * G + c;  /* W_i[o, jj*G + c] = wc[o * i * G] */
                    for (int64_t o = 0; o < G; ++o) t[o] += wc[o * i * G] * ac;
                }
            }
            for (int64_t o = 0; o < G; ++o) act[i][o] = i < nl - 1 ? relu_v(t[o]) : t[o];
            wi += G * i * G;
        }
        for (int64_t i = 0; i < nl; ++i)
            for (int64_t c = 0; c < G; ++c) best[i][c] = max_v(act[i][c], best[i][c]);
    }
    for (int64_t i = 0; i < nl; ++i)
        for (int64_t c = 0; c < G; ++c) {
            float *o = out + ((nl - 1 - i) * G + c) * L + r0;
            for (int64_t l = 0; l < nv; ++l) o[l] = best[i][c][l];
        }
}

#define EDGE_BLOCKS(GC)                                                                             \
    static void edge_blocks_##GC(const float *proj, const float *centre, const float *w, const int64_t *nb, \
                                 int64_t L, int64_t G, int64_t nl, int64_t k, int threads, float *out) {   \
        const int64_t blocks = (L + LANES - 1) / LANES;                                           \
        (void)G;                                                                                  \
        _Pragma("omp parallel for num_threads(threads > 1 ? threads : 1) schedule(static) if (threads > 1)") \
        for (int64_t blk = 0; blk < blocks; ++blk)                                                \
            edge_lanes(proj, centre, w, nb, L, GC, nl, k, blk * LANES, out);                      \
    }
EDGE_BLOCKS(6)
EDGE_BLOCKS(8)
EDGE_BLOCKS(12)
EDGE_BLOCKS(16)
EDGE_BLOCKS(G)

void cmg_edge_block(const float *proj, const float *centre, const float *w, const int64_t *nb, int64_t L,
                    int64_t G, int64_t nl, int64_t k, int threads, float *out) {
    switch (G) {
        case 6: edge_blocks_6(proj, centre, w, nb, L, G, nl, k, threads, out); break;
        case 8: edge_blocks_8(proj, centre, w, nb, L, G, nl, k, threads, out); break;
        case 12: edge_blocks_12(proj, centre, w, nb, L, G, nl, k, threads, out); break;
        case 16: edge_blocks_16(proj, centre, w, nb, L, G, nl, k, threads, out); break;
        default: edge_blocks_G(proj, centre, w, nb, L, G, nl, k, threads, out);
    }
}

/* out (B, C) = max over n < N of x (B, N, C), float32 or bfloat16 in and out (the max is one of
 * the inputs, so bf16 results are exact). PyTorch's bf16 reduction over a middle dimension ran
 * at about 0.5 ns per element here; this reads each row once, vectorised over channels. */
void cmg_max_mid(const void *x, int bf16, int64_t B, int64_t N, int64_t C, void *out, int threads) {
    const int64_t parts = threads > 1 ? threads : 1;
    const int64_t cb = 256;  /* channel tile: the running max stays in L1 */
    const int64_t tiles = (C + cb - 1) / cb;
#pragma omp parallel for num_threads(parts) schedule(static) if (parts > 1 && B * N * C >= 65536)
    for (int64_t bt = 0; bt < B * tiles; ++bt) {
        const int64_t b = bt / tiles, c0 = (bt % tiles) * cb, c1 = c0 + cb < C ? c0 + cb : C;
        float acc[256];
        for (int64_t c = c0; c < c1; ++c) acc[c - c0] = -INFINITY;
        if (bf16) {
            const uint16_t *xb = (const uint16_t *)x + b * N * C;
            for (int64_t n = 0; n < N; ++n)
                for (int64_t c = c0; c < c1; ++c) {
                    const float v = bf16_to_f32(xb[n * C + c]);
                    acc[c - c0] = v > acc[c - c0] ? v : acc[c - c0];
                }
            for (int64_t c = c0; c < c1; ++c) ((uint16_t *)out)[b * C + c] = f32_to_bf16(acc[c - c0]);
        } else {
            const float *xf = (const float *)x + b * N * C;
            for (int64_t n = 0; n < N; ++n)
                for (int64_t c = c0; c < c1; ++c) {
                    const float v = xf[n * C + c];
                    acc[c - c0] = v > acc[c - c0] ? v : acc[c - c0];
                }
            for (int64_t c = c0; c < c1; ++c) ((float *)out)[b * C + c] = acc[c - c0];
        }
    }
}

/* out[r] = max over j < k of || f[nb[r*k + j]] - f[centre(r)] ||, centre(r) = (r / m) * nh + r % m:
 * a semantic stage's per-centre feature radius (the first m of each patch's nh rows are the
 * centres). f (rows, C) float32 or bfloat16, differences and sums in float32. PyTorch gets it from
 * a float32 Gram matrix of every centre against every point (m * nh * C per patch, k/nh of it
 * used); this computes the k differences directly, and without the Gram form's cancellation. */
typedef uint32_t vu __attribute__((vector_size(4 * LANES)));

static inline vf load_lanes_f32(const float *p) { vf v; for (int l = 0; l < LANES; ++l) v[l] = p[l]; return v; }
static inline vf load_lanes_bf16(const uint16_t *p) {  /* widen: bf16 bits are the top half of a float */
    vu u;
    for (int l = 0; l < LANES; ++l) u[l] = p[l];
    return (vf)(u << 16);
}

static float sq_dist(const void *a, const void *q, int bf16, int64_t C) {
    vf acc = {0};
    int64_t c = 0;
    float s2 = 0.0f;
    if (bf16) {
        const uint16_t *x = (const uint16_t *)a, *y = (const uint16_t *)q;
        for (; c + LANES <= C; c += LANES) {
            const vf dv = load_lanes_bf16(x + c) - load_lanes_bf16(y + c);
            acc += dv * dv;
        }
        for (; c < C; ++c) {
            const float dv = bf16_to_f32(x[c]) - bf16_to_f32(y[c]);
            s2 += dv * dv;
        }
    } else {
        const float *x = (const float *)a, *y = (const float *)q;
        for (; c + LANES <= C; c += LANES) {
            const vf dv = load_lanes_f32(x + c) - load_lanes_f32(y + c);
            acc += dv * dv;
        }
        for (; c < C; ++c) {
            const float dv = x[c] - y[c];
            s2 += dv * dv;
        }
    }
    for (int l = 0; l < LANES; ++l) s2 += acc[l];
    return s2;
}

void cmg_max_dist(const void *f, int f_bf16, int64_t C, const int64_t *nb, int64_t R, int64_t k, int64_t m,
                  int64_t nh, int threads, float *out) {
    const size_t eb = f_bf16 ? 2 : 4;
#pragma omp parallel for num_threads(threads > 1 ? threads : 1) schedule(static) if (threads > 1)
    for (int64_t r = 0; r < R; ++r) {
        const char *q = (const char *)f + (size_t)(((r / m) * nh + r % m) * C) * eb;
        float best = 0.0f;
        for (int64_t j = 0; j < k; ++j) {
            const float s2 = sq_dist((const char *)f + (size_t)(nb[r * k + j] * C) * eb, q, f_bf16, C);
            best = s2 > best ? s2 : best;
        }
        out[r] = sqrtf(best);
    }
}

/* out (R, k, 3) = (p[nb[r, j]] - p[centre(r0 + r)]) / (max_j' |p[nb[r, j']] - p[centre(r0 + r)]| + eps),
 * float32: a hierarchy stage's scaled neighbour offsets d_ij for centres r0 .. r0 + R - 1 (centre(r) =
 * (r / m) * nh + r % m, p (rows, 3)). PyTorch: gather, subtract, norm, max, add, divide, six passes. */
void cmg_scaled_offsets(const float *p, const int64_t *nb, int64_t r0, int64_t R, int64_t k, int64_t m, int64_t nh,
                        float eps, int threads, float *out) {
#pragma omp parallel for num_threads(threads > 1 ? threads : 1) schedule(static) if (threads > 1 && R * k >= 4096)
    for (int64_t r = 0; r < R; ++r) {
        const float *c = p + (((r0 + r) / m) * nh + (r0 + r) % m) * 3;
        float *o = out + r * k * 3;
        float big = 0.0f;
        for (int64_t j = 0; j < k; ++j) {
            const float *q = p + nb[r * k + j] * 3;
            const float dx = q[0] - c[0], dy = q[1] - c[1], dz = q[2] - c[2];
            o[3 * j] = dx;
            o[3 * j + 1] = dy;
            o[3 * j + 2] = dz;
            const float n2 = dx * dx + dy * dy + dz * dz;
            big = n2 > big ? n2 : big;
        }
        const float inv = 1.0f / (sqrtf(big) + eps);
        for (int64_t j = 0; j < 3 * k; ++j) o[j] *= inv;
    }
}

/* cmg_sheet_knn: each query's k nearest points in space among those on its own sheet (geodesic
 * patches). Graph: CSR over N points (indptr (N+1), indices, weights w: the edge lengths). From
 * query r (graph point qi[r], position pts[qi[r]]), Dijkstra (a binary heap) settles points in
 * order of path length, up to limit[r]; a settled point at Euclidean distance e and path length g
 * is on the query's sheet when g <= ratio * e + slack. Those points are written to out[r*k ...),
 * nearest in space first (ties by smaller index), at most k; count[r] = how many. A point reached
 * only by a long detour (the far side of a thin wall, across a narrow gap) is left out. The search
 * stops early once k on-sheet points lie within radius[r] (the query's Euclidean patch radius):
 * the patch is then the Euclidean one, as on any single sheet. Rows on `threads`
 * OpenMP threads; each holds one (N,) distance array, reset where it was touched; at most `cap`
 * points settled per query. */
typedef struct { float d; int64_t v; } heap_item;

static void heap_push(heap_item *h, int64_t *n, float d, int64_t v) {
    int64_t i = (*n)++;
    while (i > 0) {
        int64_t p = (i - 1) / 2;
        if (h[p].d <= d) break;
        h[i] = h[p];
        i = p;
    }
    h[i].d = d;
    h[i].v = v;
}

static heap_item heap_pop(heap_item *h, int64_t *n) {
    heap_item top = h[0], last = h[--(*n)];
    int64_t i = 0;
    for (;;) {
        int64_t c = 2 * i + 1;
        if (c >= *n) break;
        if (c + 1 < *n && h[c + 1].d < h[c].d) ++c;
        if (last.d <= h[c].d) break;
        h[i] = h[c];
        i = c;
    }
    if (*n > 0) h[i] = last;
    return top;
}

static int rank_cmp(const void *a, const void *b) {
    const heap_item *x = (const heap_item *)a, *y = (const heap_item *)b;
    if (x->d != y->d) return x->d < y->d ? -1 : 1;
    return (x->v > y->v) - (x->v < y->v);
}

static void sheet_rows(const float *pts, const int64_t *indptr, const int64_t *indices, const float *w,
                       int64_t N, const int64_t *qi, const float *radius, const float *limit, float ratio,
                       float slack, int64_t k, int64_t cap, int64_t r0, int64_t r1, int64_t *out,
                       int64_t *count) {
    int64_t max_deg = 0;
    for (int64_t v = 0; v < N; ++v)
        if (indptr[v + 1] - indptr[v] > max_deg) max_deg = indptr[v + 1] - indptr[v];
    const int64_t room = cap * (max_deg + 1) + 1;
    float *dist = (float *)malloc(sizeof(float) * N);
    unsigned char *done = (unsigned char *)calloc(N, 1);
    int64_t *touched = (int64_t *)malloc(sizeof(int64_t) * room);
    heap_item *heap = (heap_item *)malloc(sizeof(heap_item) * room);
    heap_item *keep = (heap_item *)malloc(sizeof(heap_item) * cap);
    if (!dist || !done || !touched || !heap || !keep) {
        for (int64_t r = r0; r < r1; ++r) count[r] = -1; /* the caller falls back */
        free(dist); free(done); free(touched); free(heap); free(keep);
        return;
    }
    for (int64_t v = 0; v < N; ++v) dist[v] = INFINITY;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t src = qi[r];
        const float *q = pts + 3 * src;
        const float inside_r = radius[r] * 1.00001f;
        int64_t nh = 0, nt = 0, settled = 0, kept = 0, inside = 0;
        dist[src] = 0.0f;
        touched[nt++] = src;
        heap_push(heap, &nh, 0.0f, src);
        while (nh > 0 && settled < cap) {
            heap_item it = heap_pop(heap, &nh);
            if (done[it.v] || it.d > dist[it.v]) continue;
            if (it.d > limit[r]) break;
            done[it.v] = 1;
            ++settled;
            const float *p = pts + 3 * it.v;
            float dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2];
            float e = sqrtf(dx * dx + dy * dy + dz * dz);
            if (it.d <= ratio * e + slack) {
                keep[kept].d = e;
                keep[kept++].v = it.v;
                if (e <= inside_r && ++inside >= k) break;
            }
            for (int64_t j = indptr[it.v]; j < indptr[it.v + 1]; ++j) {
                int64_t u = indices[j];
                float nd = it.d + w[j];
                if (done[u] || !(nd < dist[u]) || nd > limit[r]) continue;
                if (dist[u] == INFINITY) {
                    if (nt >= room) continue; /* cannot happen: at most cap settled points relax edges */
                    touched[nt++] = u;
                }
                dist[u] = nd;
                if (nh < room) heap_push(heap, &nh, nd, u);
            }
        }
        for (int64_t t = 0; t < nt; ++t) {
            dist[touched[t]] = INFINITY;
            done[touched[t]] = 0;
        }
        qsort(keep, (size_t)kept, sizeof(heap_item), rank_cmp);
        if (kept > k) kept = k;
        for (int64_t j = 0; j < kept; ++j) out[r * k + j] = keep[j].v;
        count[r] = kept;
    }
    free(dist); free(done); free(touched); free(heap); free(keep);
}

void cmg_sheet_knn(const float *pts, const int64_t *indptr, const int64_t *indices, const float *w, int64_t N,
                   const int64_t *qi, const float *radius, const float *limit, int64_t Q, float ratio,
                   float slack, int64_t k, int64_t cap, int threads, int64_t *out, int64_t *count) {
    const int64_t parts = threads > 1 ? threads : 1;
#pragma omp parallel for num_threads(parts) schedule(static, 1) if (parts > 1)
    for (int64_t t = 0; t < parts; ++t)
        sheet_rows(pts, indptr, indices, w, N, qi, radius, limit, ratio, slack, k, cap, Q * t / parts,
                   Q * (t + 1) / parts, out, count);
}
