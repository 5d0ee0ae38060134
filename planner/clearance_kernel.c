/* The footprint tests of the search (planner.collision.FootprintChecker), in C.
 *
 * Why: the search spends about half its time in these tests, as chains of small NumPy operations
 * over a few hundred points each; their per-call overhead, not the arithmetic, is the cost. These
 * loops do the same arithmetic, operation for operation and in the same order, so their results are
 * bit-identical to the NumPy code (compiled with -ffp-contract=off and without -ffast-math: no fused
 * multiply-adds, no reassociation, IEEE double, round-to-nearest). planner/clearance_kernel.py binds
 * them; planner/collision.py keeps the NumPy code as the fallback of a machine without a compiler and
 * as the reference that tests/test_clearance_kernel.py compares these with, bit for bit.
 *
 * The field (bridge.model.maps.DistanceField) is its value lattice padded with a ring of zeros and
 * flattened: an index clipped into the ring reads 0 (occupied), as the NumPy look-up does. Sines and
 * cosines come from the caller (NumPy's or Python's), so no libm difference can enter.
 */
#include <math.h>
#include <stdint.h>

/* A checker: its field and its body-frame points (each (n, 2), row-major). */
typedef struct {
    const double *flat; /* padded field values, n_a x n_b, row-major */
    int64_t n_a, n_b;
    double ox, oy;      /* map origin (its yaw is 0: the binding checks) */
    double inv;         /* 1 / spacing */
    double spacing;     /* m */
    double cen_x, cen_y, r_circ, r_in;
    const double *crs;  /* coarse tile centres (n_c, 2) */
    const double *crs_r;
    int64_t n_c;
    const double *pts;  /* fine tile centres (n_p, 2) */
    const double *pts_r;
    int64_t n_p;
    const double *outl; /* outline points (n_o, 2) */
    int64_t n_o;
} caws_footprint;

/* The checker's points placed in the frames of P relative poses (planner.collision.BodyOffsets). */
typedef struct {
    const double *cen_x, *cen_y; /* (P,) */
    const double *crs_x, *crs_y; /* (P, n_c) */
    const double *out_x, *out_y; /* (P, n_o) */
} caws_offsets;

static inline double dmin(double a, double b) { return b < a ? b : a; }
static inline double dmax(double a, double b) { return b > a ? b : a; }

/* np.rint: round half to even. Adding and subtracting 1.5 * 2^52 rounds in the current (nearest-even)
 * mode exactly as rint does, for |u| < 2^51; larger magnitudes are integers already. Inline, where
 * libm's nearbyint may be a call. */
static inline double rint_even(double u) {
    const double big = 6755399441055744.0; /* 1.5 * 2^52 */
    if (!(fabs(u) < 2251799813685248.0))   /* 2^51 (and NaN) */
        return u;
    double t = u + big; /* (no -ffast-math: the compiler keeps both roundings) */
    return t - big;
}

/* DistanceField.lookup at one point: the value at the nearest lattice point and the distance to it. */
static inline void lookup(const caws_footprint *f, double x, double y, double *val, double *off) {
    double u = (x - f->ox) * f->inv;
    double v = (y - f->oy) * f->inv;
    double b = rint_even(u);
    double a = rint_even(v);
    double du = u - b;
    double dv = v - a;
    double amax = (double)f->n_a - 2.0, bmax = (double)f->n_b - 2.0;
    /* np.minimum(np.maximum(a, -1), n - 2); a NaN coordinate reads as outside (occupied). */
    a = a > -1.0 ? a : -1.0;
    a = a < amax ? a : amax;
    b = b > -1.0 ? b : -1.0;
    b = b < bmax ? b : bmax;
    int64_t ai = (int64_t)a, bi = (int64_t)b;
    *val = f->flat[(ai + 1) * f->n_b + bi + 1];
    *off = sqrt(du * du + dv * dv) * f->spacing;
}

static inline double clearance_at(const caws_footprint *f, double x, double y) {
    double val, off;
    lookup(f, x, y, &val, &off);
    return val - off;
}

/* The smallest clearance − radius (radius NULL: 0) over body points q (n, 2) placed at (px, py, c, s). */
static inline double points_min(const caws_footprint *f, double px, double py, double c, double s,
                                const double *q, const double *radius, int64_t n) {
    double lo = INFINITY;
    for (int64_t j = 0; j < n; ++j) {
        double qx = q[2 * j], qy = q[2 * j + 1];
        double d = clearance_at(f, px + c * qx - s * qy, py + s * qx + c * qy);
        if (radius)
            d = d - radius[j];
        lo = dmin(lo, d);
    }
    return lo;
}

/* FootprintChecker._centre: the field look-up at each pose's footprint centre. */
void caws_centre(const caws_footprint *f, const double *poses, const double *c, const double *s, int64_t m,
                 double *val, double *off) {
    for (int64_t i = 0; i < m; ++i) {
        const double *p = poses + 3 * i;
        lookup(f, p[0] + c[i] * f->cen_x - s[i] * f->cen_y, p[1] + s[i] * f->cen_x + c[i] * f->cen_y,
               val + i, off + i);
    }
}

/* FootprintChecker._clearance: capped clearance estimates of the poses (M, 3) from their centre
 * look-ups (val, off); the indices whose outline tier ran go to `todo`, their count is returned. */
int64_t caws_clearance(const caws_footprint *f, const double *poses, const double *c, const double *s,
                       const double *val, const double *off, int64_t m, double cap, double *out, int64_t *todo) {
    int64_t n_todo = 0;
    for (int64_t i = 0; i < m; ++i) {
        double lb = val[i] - off[i] - f->r_circ;
        double o = dmin(lb, cap);
        out[i] = o;
        if (!(lb < cap))
            continue;
        const double *p = poses + 3 * i;
        double lb2 = points_min(f, p[0], p[1], c[i], s[i], f->crs, f->crs_r, f->n_c);
        lb = dmax(o, lb2);
        o = dmin(lb, cap);
        out[i] = o;
        if (!(lb < cap))
            continue;
        double est = points_min(f, p[0], p[1], c[i], s[i], f->outl, 0, f->n_o);
        out[i] = dmin(dmax(o, est), cap);
        todo[n_todo++] = i;
    }
    return n_todo;
}

/* FootprintChecker._points_clear over the poses idx[k] (all of them when idx is NULL): ok[k] = every
 * point of tier `tier` (0 coarse, 1 fine) clears its radius + margin[k]. Returns how many are clear. */
int64_t caws_points_clear(const caws_footprint *f, const double *poses, const double *c, const double *s,
                          const int64_t *idx, int64_t k, int tier, const double *margin, uint8_t *ok) {
    const double *q = tier ? f->pts : f->crs;
    const double *radius = tier ? f->pts_r : f->crs_r;
    int64_t n = tier ? f->n_p : f->n_c, n_ok = 0;
    for (int64_t t = 0; t < k; ++t) {
        int64_t i = idx ? idx[t] : t;
        const double *p = poses + 3 * i;
        double m = margin[t];
        uint8_t clear = 1;
        for (int64_t j = 0; j < n; ++j) {
            double qx = q[2 * j], qy = q[2 * j + 1];
            double d = clearance_at(f, p[0] + c[i] * qx - s[i] * qy, p[1] + s[i] * qx + c[i] * qy);
            if (!(d >= radius[j] + m)) {
                clear = 0;
                break;
            }
        }
        ok[t] = clear;
        n_ok += clear;
    }
    return n_ok;
}

/* FootprintChecker.clearance_offsets: the capped clearance of the poses pose ∘ rel[rows[i]], the
 * checker's points already placed in each relative pose's frame, the parent pose given by its
 * position and the cosine and sine of its heading. */
void caws_clearance_offsets(const caws_footprint *f, const caws_offsets *q, double px, double py, double c,
                            double s, const int64_t *rows, int64_t m, double cap, double *out) {
    for (int64_t i = 0; i < m; ++i) {
        int64_t r = rows[i];
        double bx = q->cen_x[r], by = q->cen_y[r];
        double val, off;
        lookup(f, px + c * bx - s * by, py + s * bx + c * by, &val, &off);
        double lb = val - off - f->r_circ;
        double o = dmin(lb, cap);
        out[i] = o;
        if (!(lb < cap))
            continue;
        const double *qx = q->crs_x + r * f->n_c, *qy = q->crs_y + r * f->n_c;
        double lb2 = INFINITY;
        for (int64_t j = 0; j < f->n_c; ++j) {
            double d = clearance_at(f, px + c * qx[j] - s * qy[j], py + s * qx[j] + c * qy[j]) - f->crs_r[j];
            lb2 = dmin(lb2, d);
        }
        lb = dmax(o, lb2);
        o = dmin(lb, cap);
        out[i] = o;
        if (!(lb < cap))
            continue;
        qx = q->out_x + r * f->n_o;
        qy = q->out_y + r * f->n_o;
        double est = INFINITY;
        for (int64_t j = 0; j < f->n_o; ++j)
            est = dmin(est, clearance_at(f, px + c * qx[j] - s * qy[j], py + s * qx[j] + c * qy[j]));
        out[i] = dmin(dmax(o, est), cap);
    }
}
