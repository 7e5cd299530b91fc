/* Fixed-radius neighbour search over a sorted uniform grid: the inner loop of the cell list.
 *
 * The grid is built in torch (torchsph/neighbors.py, class _Grid): particles sorted by a linear
 * cell key whose fastest axis is the "row" axis, a per-cell [start, end) table into the sorted
 * order (or, for a sparse grid, the sorted keys to binary-search). This file only walks the
 * candidate runs of each receiver and tests |x_i - x_j| < radius exactly, in the positions'
 * own precision and with the same operation order as the pure-torch cell list (compile with
 * -ffp-contract=off), so both backends return the same pairs.
 *
 * Positions come sorted and one array per axis (xs is [d, n]), so the count pass tests each
 * contiguous run in branch-free chunks that the compiler vectorises, then appends the chunk's
 * hits to the hit list eight flags at a time.
 *
 * One call handles the receivers at sorted positions [s_begin, s_end). With offsets == NULL it
 * counts each receiver's neighbours into counts[rank] and keeps their sorted positions in a hit
 * list; the fill call of the same range then writes them from offsets[rank] on, testing only
 * the hits again. rank maps a particle to its output slot (-1: not a receiver).
 * Each receiver's pairs come in sorted-grid order, so the result does not depend on how the
 * sorted range is split between threads.
 */
#include <math.h>
#include <stdint.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

#define MAXD 3
#define MAXC 64 /* cells per axis a stencil may visit (2 sub + 1, deduplicated) */
#define CHUNK 256 /* candidates tested per vectorised loop of the count pass */

typedef struct {
    int64_t d, sub, cells_per_scene;
    const int64_t *perm;       /* [n] sorted position -> particle index */
    const int64_t *skey;       /* [n] sorted cell keys */
    const int64_t *coords;     /* [n, d] cell coordinates in sorted order, key axis order */
    const int64_t *ncell;      /* [d] cells per axis, key order (slowest first, row axis last) */
    const int64_t *wrap;       /* [d] 1 where the key-order axis is periodic */
    const int64_t *cell_start; /* dense [cells] table, or NULL: binary search in skey */
    const int64_t *cell_end;
    const int64_t *rank;       /* [n] particle -> receiver slot or -1; NULL: slot = index */
    int64_t n;
} grid_t;

static int64_t lower_bound(const int64_t *a, int64_t n, int64_t v) {
    int64_t lo = 0, hi = n;
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (a[mid] < v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

static void run_range(const grid_t *g, int64_t klo, int64_t khi, int64_t *start, int64_t *end) {
    if (g->cell_start) {
        *start = g->cell_start[klo];
        *end = g->cell_end[khi];
    } else {
        *start = lower_bound(g->skey, g->n, klo);
        *end = lower_bound(g->skey, g->n, khi + 1);
    }
}

/* cells visited along a slow axis: c - sub .. c + sub, clipped, or wrapped and deduplicated.
 * Wrapped axes go through the offsets in the pure-torch order (offsets taken modulo m and
 * sorted: 0 .. sub, then -sub .. -1), so both backends list each receiver's pairs alike. */
static int64_t axis_cells(int64_t c, int64_t m, int64_t sub, int64_t wrap, int64_t *out) {
    int64_t k = 0;
    if (wrap && 2 * sub + 1 >= m) {
        for (int64_t v = 0; v < m; ++v) out[k++] = (c + v) % m;
        return k;
    }
    if (wrap) {
        for (int64_t o = 0; o <= sub; ++o) out[k++] = (c + o) % m;
        for (int64_t o = -sub; o < 0; ++o) out[k++] = (c + o + m) % m;
        return k;
    }
    for (int64_t o = -sub; o <= sub; ++o)
        if (c + o >= 0 && c + o < m) out[k++] = c + o;
    return k;
}

/* runs [lo, hi] (inclusive) along the row axis */
static int64_t row_spans(int64_t c, int64_t m, int64_t sub, int64_t wrap, int64_t *lo, int64_t *hi) {
    if (wrap && 2 * sub + 1 >= m) { lo[0] = 0; hi[0] = m - 1; return 1; }
    int64_t k = 0;
    lo[k] = c - sub < 0 ? 0 : c - sub;
    hi[k] = c + sub > m - 1 ? m - 1 : c + sub;
    ++k;
    if (wrap && c - sub < 0) { lo[k] = c - sub + m; hi[k] = m - 1; ++k; }
    if (wrap && c + sub >= m) { lo[k] = 0; hi[k] = c + sub - m; ++k; }
    return k;
}

/* the positions t0 + k of the hits (hit[k] = 1; hit[len .. len + 7] = 0) appended to list at h:
 * eight flags at a time, so that the misses cost one test per eight */
static inline int64_t compact_hits(const uint8_t *hit, int64_t len, int64_t t0, uint32_t *list, int64_t h) {
    for (int64_t k = 0; k < len; k += 8) {
        uint64_t w;
        memcpy(&w, hit + k, 8);
#if defined(__GNUC__) && defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
        while (w) {
            list[h++] = (uint32_t)(t0 + k + (__builtin_ctzll(w) >> 3));
            w &= w - 1;
        }
#else
        if (w)
            for (int64_t b = 0; b < 8; ++b)
                if (hit[k + b]) list[h++] = (uint32_t)(t0 + k + b);
#endif
    }
    return h;
}

/* The candidate loop, specialised on the dimension D and on whether any axis is periodic.
 *
 * Count pass (offsets == NULL): every candidate of every run is tested, and the sorted position t
 * of each hit (not the receiver itself) is kept in this call's hit list, a growing buffer; the
 * list goes into *hits, for the fill pass of the same receivers. Fill pass: the hits of
 * each receiver come from that list, so only the pairs found are tested again (for the same
 * r_ij and distance bits) and written out, from offsets[slot] on; the list is freed. Returns
 * the number of pairs, or -1 where the list cannot be allocated. */
#define DEFINE_KERNEL(NAME, T, ROUND, SQRT, D, PERIODIC)                                            \
static int64_t NAME(const grid_t *g, const T *xs, const T *length, T r2, int64_t s_begin,           \
                    int64_t s_end, int64_t *counts, const int64_t *offsets, int64_t *out_i,         \
                    int64_t *out_j, T *out_r, T *out_dist, uint32_t **hits) {                       \
    const int64_t sub = g->sub, nslow = D - 1;                                                      \
    const T *X[D];                                                                                  \
    for (int a = 0; a < D; ++a) X[a] = xs + a * g->n;                                               \
    int64_t total = 0;                                                                              \
    if (offsets) { /* fill: the pairs of the count pass's hit list */                               \
        const uint32_t *list = *hits;                                                               \
        int64_t h = 0;                                                                              \
        for (int64_t s = s_begin; s < s_end; ++s) {                                                 \
            const int64_t i = g->perm[s];                                                           \
            const int64_t slot = g->rank ? g->rank[i] : i;                                          \
            if (slot < 0) continue;                                                                 \
            T xi[D];                                                                                \
            for (int a = 0; a < D; ++a) xi[a] = X[a][s];                                            \
            int64_t w = offsets[slot];                                                              \
            const int64_t found = counts[slot];                                                     \
            for (int64_t k = 0; k < found; ++k, ++w) {                                              \
                const int64_t t = list[h + k];                                                      \
                T d2 = 0;                                                                           \
                for (int a = 0; a < D; ++a) {                                                       \
                    T v = xi[a] - X[a][t];                                                          \
                    if (PERIODIC && length[a] > 0) v = v - ROUND(v / length[a]) * length[a];        \
                    out_r[w * D + a] = v;                                                           \
                    d2 = a == 0 ? v * v : d2 + v * v;                                               \
                }                                                                                   \
                out_i[w] = i;                                                                       \
                out_j[w] = g->perm[t];                                                              \
                out_dist[w] = SQRT(d2);                                                             \
            }                                                                                       \
            h += found;                                                                             \
            total += found;                                                                         \
        }                                                                                           \
        free(*hits);                                                                                \
        *hits = NULL;                                                                               \
        return total;                                                                               \
    }                                                                                               \
    int64_t cells[MAXD - 1][MAXC], ncells[MAXD - 1], lo[3], hi[3];                                  \
    uint32_t *list = NULL;                                                                          \
    int64_t cap = 0, h = 0;                                                                         \
    uint8_t hit[CHUNK + 8];                                                                         \
    for (int64_t s = s_begin; s < s_end; ++s) {                                                     \
        const int64_t i = g->perm[s];                                                               \
        const int64_t slot = g->rank ? g->rank[i] : i;                                              \
        if (slot < 0) continue;                                                                     \
        const int64_t *c = g->coords + s * D;                                                       \
        const int64_t base0 = g->skey[s] / g->cells_per_scene;                                      \
        for (int64_t a = 0; a < nslow; ++a)                                                         \
            ncells[a] = axis_cells(c[a], g->ncell[a], sub, g->wrap[a], cells[a]);                   \
        const int64_t mrow = g->ncell[D - 1];                                                       \
        const int64_t nspan = row_spans(c[D - 1], mrow, sub, g->wrap[D - 1], lo, hi);               \
        T xi[D];                                                                                    \
        for (int a = 0; a < D; ++a) xi[a] = X[a][s];                                                \
        const int64_t h0 = h;                                                                       \
        int64_t ncombo = 1;                                                                         \
        for (int64_t a = 0; a < nslow; ++a) ncombo *= ncells[a];                                    \
        for (int64_t combo = 0; combo < ncombo; ++combo) {                                          \
            int64_t rem = combo, key = base0, idx[MAXD - 1];                                        \
            for (int64_t a = nslow - 1; a >= 0; --a) { idx[a] = rem % ncells[a]; rem /= ncells[a]; } \
            for (int64_t a = 0; a < nslow; ++a) key = key * g->ncell[a] + cells[a][idx[a]];         \
            key *= mrow;                                                                            \
            for (int64_t sp = 0; sp < nspan; ++sp) {                                                \
                int64_t start, end;                                                                 \
                run_range(g, key + lo[sp], key + hi[sp], &start, &end);                             \
                if (h + (end - start) > cap) {                                                      \
                    int64_t grown = 2 * cap > h + (end - start) ? 2 * cap : h + (end - start) + 4096; \
                    uint32_t *more = (uint32_t *)realloc(list, (size_t)grown * sizeof(uint32_t));   \
                    if (!more) { free(list); return -1; }                                           \
                    list = more;                                                                    \
                    cap = grown;                                                                    \
                }                                                                                   \
                /* the test in chunks, a loop the compiler vectorises; then the chunk's hits  \
                   appended to the list, eight flags at a time (compact_hits) */                \
                for (int64_t t0 = start; t0 < end; t0 += CHUNK) {                                   \
                    const int64_t len = end - t0 < CHUNK ? end - t0 : CHUNK;                        \
                    for (int64_t k = 0; k < len; ++k) {                                             \
                        T d2 = 0;                                                                   \
                        for (int a = 0; a < D; ++a) {                                               \
                            T v = xi[a] - X[a][t0 + k];                                             \
                            if (PERIODIC && length[a] > 0) v = v - ROUND(v / length[a]) * length[a]; \
                            d2 = a == 0 ? v * v : d2 + v * v;                                       \
                        }                                                                           \
                        hit[k] = d2 < r2;                                                           \
                    }                                                                               \
                    if (s >= t0 && s < t0 + len) hit[s - t0] = 0; /* not the receiver itself */     \
                    for (int64_t k = len; k < len + 8; ++k) hit[k] = 0;                             \
                    h = compact_hits(hit, len, t0, list, h);                                        \
                }                                                                                   \
            }                                                                                       \
        }                                                                                           \
        counts[slot] = h - h0;                                                                      \
        total += h - h0;                                                                            \
    }                                                                                               \
    *hits = list;                                                                                   \
    return total;                                                                                   \
}

#define DEFINE_SEARCH(NAME, T, ROUND, SQRT)                                                         \
DEFINE_KERNEL(NAME##_2, T, ROUND, SQRT, 2, 0)                                                       \
DEFINE_KERNEL(NAME##_2p, T, ROUND, SQRT, 2, 1)                                                      \
DEFINE_KERNEL(NAME##_3, T, ROUND, SQRT, 3, 0)                                                       \
DEFINE_KERNEL(NAME##_3p, T, ROUND, SQRT, 3, 1)                                                      \
int64_t NAME(const grid_t *g, const T *xs, const T *length, T r2, int64_t s_begin, int64_t s_end,   \
             int64_t *counts, const int64_t *offsets, int64_t *out_i, int64_t *out_j, T *out_r,     \
             T *out_dist, uint32_t **hits) {                                                        \
    int periodic = 0;                                                                               \
    for (int64_t a = 0; a < g->d; ++a) periodic |= length[a] > 0;                                   \
    if (g->d == 2)                                                                                  \
        return (periodic ? NAME##_2p : NAME##_2)(g, xs, length, r2, s_begin, s_end, counts,         \
                                                 offsets, out_i, out_j, out_r, out_dist, hits);     \
    if (g->d == 3)                                                                                  \
        return (periodic ? NAME##_3p : NAME##_3)(g, xs, length, r2, s_begin, s_end, counts,         \
                                                 offsets, out_i, out_j, out_r, out_dist, hits);     \
    return -1;                                                                                      \
}

DEFINE_SEARCH(tsph_search_f32, float, nearbyintf, sqrtf)
DEFINE_SEARCH(tsph_search_f64, double, nearbyint, sqrt)

/* A stable counting sort of cell keys: particle i (in index order) goes to the next free slot
 * of its cell, next[key[i]]++ (next: a copy of the cells' start table, changed here). The same
 * order as a stable sort by key, in one pass. */
void tsph_counting_sort(const int64_t *key, int64_t n, int64_t *next, int64_t *perm, int64_t *skey) {
    for (int64_t i = 0; i < n; ++i) {
        const int64_t s = next[key[i]]++;
        perm[s] = i;
        skey[s] = key[i];
    }
}

/* the hit lists of count passes whose fill pass did not run (an error between the two) */
void tsph_free_hits(uint32_t **hits, int64_t n) {
    for (int64_t k = 0; k < n; ++k) {
        free(hits[k]);
        hits[k] = NULL;
    }
}

/* the layout of grid_t, checked from Python before the first call */
int64_t tsph_grid_size(void) { return (int64_t)sizeof(grid_t); }
