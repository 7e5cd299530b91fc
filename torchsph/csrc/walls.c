/* The wall constraint of a step in one pass over the pairs (torchsph/boundary.py,
 * keep_out_of_walls, which stays the definition and is the reference this loop is tested
 * against).
 *
 * Pairs come sorted by receiver: receiver i's pairs are [ptr[i], ptr[i + 1]). For each pair
 * e = (i, b) with b a wall particle, u_e = r_ij[e] / max(dist[e], floor) is the direction from
 * the wall particle to i at the step's start, and
 *
 *   depth_e = min_distance - (x_i - x_b) . u_e      (x: the positions after the step)
 *
 * is how far i is too close to b, or through the wall. Each pass moves i by the deepest
 * violation (depth > tol; the first pair of equals) back along u_e, x_i += depth u_e, and takes
 * off the velocity towards the wall relative to the wall particle's,
 * v_i += -min((v_i - v_b) . u_e, 0) u_e; up to `passes` passes, until i violates no pair.
 * A particle's corrections depend only on its own position and velocity (the walls do not
 * move here), so running a particle's passes one after another gives the reference's passes
 * over all particles at once. pos and vel are updated in place on the receiver rows; the
 * return value counts the receivers corrected. One call handles the receivers [r0, r1).
 */
#include <stdint.h>

#define WALLS(NAME, REAL, d)                                                                       \
    int64_t NAME(const int64_t *ptr, const int64_t *recv, const int64_t *j, const uint8_t *wall,  \
                 const REAL *rij, const REAL *dist, double min_distance, int64_t passes,           \
                 REAL *pos, REAL *vel, int64_t r0, int64_t r1) {                                   \
        const REAL md = (REAL)min_distance, tol = (REAL)(1e-12 * min_distance);                    \
        const REAL floor_ = (REAL)(1e-12 * min_distance);                                          \
        int64_t corrected = 0;                                                                     \
        for (int64_t r = r0; r < r1; ++r) {                                                        \
            const int64_t i = recv[r];                                                             \
            REAL *xi = pos + i * d, *vi = vel + i * d;                                             \
            int moved = 0;                                                                         \
            for (int64_t pass = 0; pass < passes; ++pass) {                                        \
                int64_t best = -1;                                                                 \
                REAL worst = 0, ub[3] = {0, 0, 0};                                                 \
                for (int64_t e = ptr[r]; e < ptr[r + 1]; ++e) {                                    \
                    const int64_t b = j[e];                                                        \
                    if (!wall[b]) continue;                                                        \
                    const REAL de = dist[e] < floor_ ? floor_ : dist[e]; /* NaN stays, as in torch */ \
                    REAL u[3], dot = 0;                                                            \
                    for (int a = 0; a < d; ++a) {                                                  \
                        u[a] = rij[e * d + a] / de;                                                \
                        const REAL diff = xi[a] - pos[b * d + a];                                  \
                        dot = a == 0 ? diff * u[a] : dot + diff * u[a];                            \
                    }                                                                              \
                    const REAL depth = md - dot;                                                   \
                    if (depth > tol && (best < 0 || depth > worst)) {                              \
                        best = b;                                                                  \
                        worst = depth;                                                             \
                        for (int a = 0; a < d; ++a) ub[a] = u[a];                                  \
                    }                                                                              \
                }                                                                                  \
                if (best < 0) break;                                                               \
                REAL rel = 0;                                                                      \
                for (int a = 0; a < d; ++a) {                                                      \
                    xi[a] = xi[a] + worst * ub[a];                                                 \
                    const REAL dv = (vi[a] - vel[best * d + a]) * ub[a];                           \
                    rel = a == 0 ? dv : rel + dv;                                                  \
                }                                                                                  \
                /* -min(rel, 0) as torch's -clamp(max=0) makes it: NaN stays, -0 gives +0 */        \
                const REAL k = -(rel > 0 ? (REAL)0 : rel);                                         \
                for (int a = 0; a < d; ++a) vi[a] = vi[a] + k * ub[a];                             \
                moved = 1;                                                                         \
            }                                                                                      \
            corrected += moved;                                                                    \
        }                                                                                          \
        return corrected;                                                                          \
    }

WALLS(tsph_walls_f32_2, float, 2)
WALLS(tsph_walls_f32_3, float, 3)
WALLS(tsph_walls_f64_2, double, 2)
WALLS(tsph_walls_f64_3, double, 3)
