/* The kernel values and gradients of a step's pairs in one pass (torchsph/kernels.py).
 *
 * For each pair e, from its distance r = dist[e] and vector r_ij = rij[e, :]:
 *
 *   W[e]       = W(r)
 *   grad[e, :] = W'(r) / r * r_ij      (0 at r = 0, as r_ij is)
 *
 * for the kernels that have a loop here: kind 0 the cubic spline, kind 1 Wendland C2 (support
 * 2h, norm = sigma_d / h^d). The formulas are those of torchsph/kernels.py, which stays the
 * definition: the torch methods are the reference these loops are tested against. One call
 * handles the pairs [e0, e1), so a pool of threads splits them.
 */
#include <stdint.h>

#define KERNEL(NAME, REAL, d)                                                                      \
    void NAME(const REAL *rij, const REAL *dist, int64_t kind, double h, double norm, REAL *W,    \
              REAL *grad, int64_t e0, int64_t e1) {                                               \
        const REAL inv_h = (REAL)(1.0 / h), c = (REAL)norm, cg = (REAL)(norm / (h * h));           \
        for (int64_t e = e0; e < e1; ++e) {                                                        \
            const REAL q = dist[e] * inv_h;                                                        \
            REAL w, f;                                                                             \
            if (kind == 0) {                                                                       \
                REAL t = (REAL)2 - q;                                                              \
                t = t > 0 ? t : 0;                                                                 \
                if (q < 1) {                                                                       \
                    w = (REAL)1 - (REAL)1.5 * q * q + (REAL)0.75 * q * q * q;                      \
                    f = (REAL)2.25 * q - (REAL)3;                                                  \
                } else {                                                                           \
                    w = (REAL)0.25 * t * t * t;                                                    \
                    f = (REAL)-0.75 * t * t / q;                                                   \
                }                                                                                  \
            } else {                                                                               \
                REAL t = (REAL)1 - (REAL)0.5 * q;                                                  \
                t = t > 0 ? t : 0;                                                                 \
                w = t * t * t * t * ((REAL)2 * q + (REAL)1);                                       \
                f = (REAL)-5 * t * t * t;                                                          \
            }                                                                                      \
            W[e] = c * w;                                                                          \
            f *= cg;                                                                               \
            for (int64_t a = 0; a < d; ++a) grad[e * d + a] = rij[e * d + a] * f;                  \
        }                                                                                          \
    }

KERNEL(tsph_kernel_f32_2, float, 2)
KERNEL(tsph_kernel_f32_3, float, 3)
KERNEL(tsph_kernel_f64_2, double, 2)
KERNEL(tsph_kernel_f64_3, double, 3)
