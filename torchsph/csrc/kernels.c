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

/* The operations follow the torch methods' order and grouping (kernels.py): W from q = r / h,
 * the gradient factor from q = r * (1 / h), the constants formed in double as Python forms them
 * and rounded to REAL once. The cubic spline then gives the torch methods' bits (tested);
 * Wendland's W differs in the last bit where torch's pow(t, 4) rounds otherwise than
 * (t t)(t t). A systematic difference matters: W's q taken from the reciprocal, about 1e-16
 * smaller, made the VD dam break of docs/results.md diverge at 4.5 s in five of five runs where
 * the torch kernel finished in five of five. */
#define KERNEL(NAME, REAL, d)                                                                      \
    void NAME(const REAL *rij, const REAL *dist, int64_t kind, double h, double norm, REAL *W,    \
              REAL *grad, int64_t e0, int64_t e1) {                                               \
        const REAL hh = (REAL)h, inv_h = (REAL)(1.0 / h), c = (REAL)norm;                          \
        const double cg = norm / (h * h);                                                          \
        const REAL a1 = (REAL)(2.25 * cg), a0 = (REAL)(3.0 * cg), a2 = (REAL)(-0.75 * cg);         \
        const REAL b0 = (REAL)(-0.5 / h), b1 = (REAL)(-5.0 * cg);                                  \
        for (int64_t e = e0; e < e1; ++e) {                                                        \
            const REAL qw = dist[e] / hh; /* W's q, as W(r) = norm f(r / h) */                    \
            REAL w, f;                                                                             \
            if (kind == 0) {                                                                       \
                REAL tw = (REAL)2 - qw;                                                            \
                tw = tw > 0 ? tw : 0;                                                              \
                w = qw < 1 ? (REAL)1 - (REAL)1.5 * (qw * qw) + (REAL)0.75 * (qw * qw * qw)          \
                           : (REAL)0.25 * (tw * tw * tw);                                          \
                const REAL q = dist[e] * inv_h; /* the gradient's q, as dW_over_r forms it */      \
                REAL t = (REAL)2 - q;                                                              \
                t = t > 0 ? t : 0;                                                                 \
                f = q < 1 ? q * a1 - a0 : (t * t) * a2 / (q > 1 ? q : (REAL)1);                    \
            } else {                                                                               \
                REAL tw = (REAL)1 - (REAL)0.5 * qw;                                                \
                tw = tw > 0 ? tw : 0;                                                              \
                w = (tw * tw) * (tw * tw) * ((REAL)2 * qw + (REAL)1);                              \
                REAL t = dist[e] * b0 + (REAL)1;                                                   \
                t = t > 0 ? t : 0;                                                                 \
                f = (t * t * t) * b1;                                                              \
            }                                                                                      \
            W[e] = c * w;                                                                          \
            for (int64_t a = 0; a < d; ++a) grad[e * d + a] = rij[e * d + a] * f;                  \
        }                                                                                          \
    }

KERNEL(tsph_kernel_f32_2, float, 2)
KERNEL(tsph_kernel_f32_3, float, 3)
KERNEL(tsph_kernel_f64_2, double, 2)
KERNEL(tsph_kernel_f64_3, double, 3)
