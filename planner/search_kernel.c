/* The search's inner loops in C: the footprint tests (planner.collision.FootprintChecker), one
 * expansion of the search (planner.search._Run.expand), the obstacle heuristic's grid Dijkstra
 * (planner.grid_dijkstra) and the distance-field look-up (bridge.model.maps.DistanceField).
 *
 * Why: these were chains of small NumPy operations over a few hundred values each; their per-call
 * overhead, not the arithmetic, was the cost. These loops do the same arithmetic, operation for
 * operation and in the same order, so their results are bit-identical to the NumPy code (compiled
 * with -ffp-contract=off and without -ffast-math: no fused multiply-adds, no reassociation, IEEE
 * double, round-to-nearest). planner/search_kernel.py binds them; the NumPy code stays as the
 * fallback of a machine without a compiler and as the reference that tests/test_search_kernel.py
 * compares these with, bit for bit.
 *
 * The field is its value lattice padded with a ring of zeros and flattened: an index clipped into the
 * ring reads 0 (occupied), as the NumPy look-up does. Sines and cosines come from the caller (NumPy's
 * or Python's math module), so no libm difference can enter.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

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

/* np.rint: round half to even. For |u| < 2^52, |u| + 2^52 lies in [2^52, 2^53), where the doubles are
 * the integers, so the addition rounds |u| to an integer in the current (nearest-even) mode exactly
 * as rint does; the sign goes back on (rint(-0.3) is -0.0). Larger magnitudes are integers already
 * (and a NaN stays NaN). Inline, where libm's nearbyint may be a call. */
static inline double rint_even(double u) {
    const double two52 = 4503599627370496.0; /* 2^52 */
    double a = fabs(u);
    if (!(a < two52))
        return u;
    double t = (a + two52) - two52; /* (no -ffast-math: the compiler keeps both roundings) */
    return copysign(t, u);
}

/* DistanceField.lookup at one point: the value at the nearest lattice point and the distance to it. */
static inline void lookup(const caws_footprint *f, double x, double y, double *val, double *off) {
    double u = (x - f->ox) * f->inv;
    double v = (y - f->oy) * f->inv;
    if (isnan(u) || isnan(v)) { /* fail safe: an undefined point reads as occupied (NumPy would raise) */
        *val = 0.0;
        *off = 0.0;
        return;
    }
    double b = rint_even(u);
    double a = rint_even(v);
    double du = u - b;
    double dv = v - a;
    double amax = (double)f->n_a - 2.0, bmax = (double)f->n_b - 2.0;
    /* np.minimum(np.maximum(a, -1), n - 2): beyond the lattice, the ring of zeros (occupied). */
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
/* True when every point of tier `tier` (0 coarse, 1 fine) of the footprint at pose p (c, s: its
 * heading's cosine and sine) clears its radius + margin. */
static inline int pose_clear(const caws_footprint *f, const double *p, double c, double s, int tier, double margin) {
    const double *q = tier ? f->pts : f->crs;
    const double *radius = tier ? f->pts_r : f->crs_r;
    int64_t n = tier ? f->n_p : f->n_c;
    for (int64_t j = 0; j < n; ++j) {
        double qx = q[2 * j], qy = q[2 * j + 1];
        double d = clearance_at(f, p[0] + c * qx - s * qy, p[1] + s * qx + c * qy);
        if (!(d >= radius[j] + margin))
            return 0;
    }
    return 1;
}

/* ClearancePolicy's exempt zones (planner.collision.FloorZones.exempt): within sqrt(zone2) of a or b. */
static inline int exempt(double x, double y, double zone2, double ax, double ay, double bx, double by) {
    double dx = x - ax, dy = y - ay, ex = x - bx, ey = y - by;
    return (dx * dx + dy * dy <= zone2) || (ex * ex + ey * ey <= zone2);
}

int64_t caws_points_clear(const caws_footprint *f, const double *poses, const double *c, const double *s,
                          const int64_t *idx, int64_t k, int tier, const double *margin, uint8_t *ok) {
    int64_t n_ok = 0;
    for (int64_t t = 0; t < k; ++t) {
        int64_t i = idx ? idx[t] : t;
        ok[t] = (uint8_t)pose_clear(f, poses + 3 * i, c[i], s[i], tier, margin[t]);
        n_ok += ok[t];
    }
    return n_ok;
}

/* FootprintChecker.sweep_clearance after its sample poses (M, 3) are placed (c, s: NumPy's cos and sin
 * of their headings): the centre pre-check (unless `verified`), the capped clearance estimates into
 * `out`, the floor (`has_floor`: `minimum` except within sqrt(zone2) of (ax, ay) or (bx, by), at the
 * poses' origins), then the proof that the samples clear the fine tiles by `margin`. Returns 0: not
 * free or below the floor; 1: free, `out` holds the estimates; 2: the Python caller must run the
 * refining swept test (planner.collision.FootprintChecker.sweep_free) to decide. `scratch`: 3 M. */
int64_t caws_sweep_clearance(const caws_footprint *f, const double *poses, const double *c, const double *s,
                             int64_t m, double cap, int64_t verified, int64_t has_floor, double minimum,
                             double zone2, double ax, double ay, double bx, double by, double margin,
                             double *out, double *scratch) {
    double *val = scratch, *off = scratch + m;
    int64_t *todo = (int64_t *)(scratch + 2 * m);
    caws_centre(f, poses, c, s, m, val, off);
    if (!verified)
        for (int64_t i = 0; i < m; ++i)
            if (val[i] + off[i] < f->r_in)
                return 0;
    int64_t n_todo = caws_clearance(f, poses, c, s, val, off, m, cap, out, todo);
    if (has_floor)
        for (int64_t i = 0; i < m; ++i)
            if (out[i] < minimum && !exempt(poses[3 * i], poses[3 * i + 1], zone2, ax, ay, bx, by))
                return 0;
    if (verified)
        return 1;
    if (cap < margin)
        return 2;
    if (n_todo == 0)
        return 1;
    for (int64_t t = 0; t < n_todo; ++t)
        if (!pose_clear(f, poses + 3 * todo[t], c[todo[t]], s[todo[t]], 1, margin))
            return 2;
    return 1;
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

/* ------------------------------------------------------------------------------------------------
 * One expansion of the search (planner.search._Run.expand), steps 1 and 3-5: where every primitive
 * ends and in which lattice cell (planner.lattice.Lattice.keys), which improve an open cell, their
 * clearance terms (planner.clearance.ClearancePolicy.successors), f = g + k_h max(h, yaw term), one
 * successor per cell (planner.open_list.one_per_cell) and the batch sorted by f (stable). Step 2, the
 * edge timing, stays in Python (memoised per wheel state); its costs come in as `cost`.
 */

typedef struct {
    /* the lattice (planner.lattice.Lattice; an unrotated map frame) */
    int64_t nx, ny, n_headings;
    double lox, loy, linv; /* origin, 1 / resolution */
    double hb_scale;       /* n_headings / (2 pi) */
    /* the primitive table: relative end poses, footprint travel */
    int64_t n_prim;
    const double *ex, *ey, *eth, *travel;
    /* this search: per-key best g and closed flags (updated in place), per-cell heuristic (s) */
    double *best_g;
    const uint8_t *closed;
    const double *h2d;
    double goal_yaw, inv_yaw_rate, k_h;
    /* the clearance policy (planner.clearance.ClearancePolicy) */
    double cap, minimum, zone2, sx, sy, gx, gy, half_ppm, inv_desired;
    int64_t use_penalty;
    const caws_footprint *fp;
    const caws_offsets *offsets;
} caws_expander;

/* Python's and NumPy's floored float modulo (the sign of the divisor). */
static inline double pymod(double a, double b) {
    double m = fmod(a, b);
    if (m != 0.0) {
        if ((b < 0.0) != (m < 0.0))
            m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

static inline double shortfall(double clr, double inv_desired) {
    double s = dmin(dmax(1.0 - clr * inv_desired, 0.0), 1.0);
    return s * s;
}

/* Stable merge sort of idx[0..n) by less(a, b); tmp has room for n. */
typedef int (*less_fn)(const void *ctx, int64_t a, int64_t b);

static void merge_sort(int64_t *idx, int64_t *tmp, int64_t n, less_fn less, const void *ctx) {
    if (n < 2)
        return;
    if (n <= 16) { /* insertion sort: stable */
        for (int64_t i = 1; i < n; ++i) {
            int64_t v = idx[i], j = i;
            while (j > 0 && less(ctx, v, idx[j - 1])) {
                idx[j] = idx[j - 1];
                --j;
            }
            idx[j] = v;
        }
        return;
    }
    int64_t h = n / 2;
    merge_sort(idx, tmp, h, less, ctx);
    merge_sort(idx + h, tmp, n - h, less, ctx);
    int64_t i = 0, j = h, k = 0;
    while (i < h && j < n)
        tmp[k++] = less(ctx, idx[j], idx[i]) ? idx[j++] : idx[i++]; /* ties: the left one first */
    while (i < h)
        tmp[k++] = idx[i++];
    while (j < n)
        tmp[k++] = idx[j++];
    for (k = 0; k < n; ++k)
        idx[k] = tmp[k];
}

typedef struct {
    const int64_t *key;
    const uint8_t *blocked; /* NULL: no clearance estimates */
    const double *g, *f;
} batch_view;

/* np.lexsort((g, blocked, key)): by key, then not-blocked first, then g. */
static int less_cell(const void *ctx, int64_t a, int64_t b) {
    const batch_view *v = ctx;
    if (v->key[a] != v->key[b])
        return v->key[a] < v->key[b];
    if (v->blocked && v->blocked[a] != v->blocked[b])
        return v->blocked[a] < v->blocked[b];
    return v->g[a] < v->g[b];
}

static int less_f(const void *ctx, int64_t a, int64_t b) {
    const batch_view *v = ctx;
    return v->f[a] < v->f[b];
}

/* The search's node store (planner.open_list.Nodes), struct of arrays; capacity checked by the caller. */
typedef struct {
    double *pose;      /* (cap, 3) */
    double *steer;     /* (cap, N) */
    int8_t *dflag;     /* (cap, N) */
    double *rate;      /* (cap, N + 1) */
    double *g, *dt, *wait;
    int64_t *parent, *prim, *phase, *key;
    uint8_t *verified, *floored;
    double *clear;
    int64_t n_wheels;
} caws_nodes;

/* The edges of every primitive from one wheel state (planner.expansion.EdgeBatch). */
typedef struct {
    const double *cost, *dt, *wait;
    const uint8_t *stop;
    const double *steer;   /* (P, N) */
    const int8_t *dflag;   /* (P, N) */
    const double *rate;    /* (P, N + 1) */
} caws_edges;

/* Expand node `parent` at (px, py, pth) (c, s: math.cos / math.sin of pth) with cost g_i, clearance
 * estimate clear_i and phase phase_i, its edges `ed` timed from its wheel state: the kept successors
 * are appended to the node store at index a0 (room for n_prim more is the caller's job), ascending in
 * f (stable), their f values written to out_f; best_g of their keys set. Returns how many. `work`:
 * scratch of 12 * n_prim eight-byte slots; `sweep_radius` (n_prim,): the parent's centre clearance
 * above which a successor's sweep is proven free (verified) and, plus the floor, floored. */
int64_t caws_expand(const caws_expander *e, double px, double py, double pth, double c, double s, double g_i,
                    double clear_i, int64_t phase_i, int64_t parent, int64_t a0, const caws_nodes *nd,
                    const caws_edges *ed, const double *sweep_radius, double *out_f, int64_t *work) {
    int64_t P = e->n_prim;
    int64_t *sel = work, *cellv = work + P, *keyv = work + 2 * P, *order = work + 3 * P, *tmp = work + 4 * P;
    uint8_t *blocked = (uint8_t *)(work + 5 * P);
    double *gv = (double *)(work + 6 * P), *fv = gv + P, *cv = gv + 2 * P;
    double *xv = gv + 3 * P, *yv = gv + 4 * P, *thv = gv + 5 * P;
    const double *cost = ed->cost;
    int64_t m = 0;
    /* 1-2. Where every primitive ends, its cell, and whether it improves an open cell. */
    for (int64_t r = 0; r < P; ++r) {
        double x = px + c * e->ex[r] - s * e->ey[r];
        double y = py + s * e->ex[r] + c * e->ey[r];
        double th = pth + e->eth[r];
        double fx = (x - e->lox) * e->linv, fy = (y - e->loy) * e->linv;
        if (!(fx >= 0.0 && fx < (double)e->nx && fy >= 0.0 && fy < (double)e->ny))
            continue;
        if (!(fabs(th) < 1e15)) /* (a non-finite or absurd heading has no bin: never from a valid search) */
            continue;
        int64_t cell = (int64_t)fy * e->nx + (int64_t)fx;
        int64_t hb = (int64_t)floor(th * e->hb_scale) % e->n_headings;
        if (hb < 0)
            hb += e->n_headings;
        int64_t key = cell * e->n_headings + hb;
        double g = g_i + cost[r];
        if (!(g < e->best_g[key]) || e->closed[key])
            continue;
        sel[m] = r;
        cellv[m] = cell;
        keyv[m] = key;
        gv[m] = g;
        xv[m] = x;
        yv[m] = y;
        thv[m] = th;
        ++m;
    }
    if (m == 0)
        return 0;
    /* 3. Clearance: the floor and the penalty. */
    int aware = e->cap > 0.0;
    if (aware) {
        caws_clearance_offsets(e->fp, e->offsets, px, py, c, s, sel, m, e->cap, cv);
        double sf_parent = e->use_penalty ? shortfall(clear_i, e->inv_desired) : 0.0;
        int64_t k = 0;
        for (int64_t t = 0; t < m; ++t) {
            double clr = cv[t], g = gv[t];
            int keep = 1;
            if (e->minimum > 0.0 && !(clr >= e->minimum))
                keep = exempt(xv[t], yv[t], e->zone2, e->sx, e->sy, e->gx, e->gy);
            if (e->use_penalty) {
                g = g + (e->half_ppm * e->travel[sel[t]]) * (sf_parent + shortfall(clr, e->inv_desired));
                keep = keep && (g < e->best_g[keyv[t]]);
            }
            if (!keep)
                continue;
            sel[k] = sel[t];
            cellv[k] = cellv[t];
            keyv[k] = keyv[t];
            gv[k] = g;
            cv[k] = clr;
            xv[k] = xv[t];
            yv[k] = yv[t];
            thv[k] = thv[t];
            ++k;
        }
        m = k;
        if (m == 0)
            return 0;
    } else {
        for (int64_t t = 0; t < m; ++t)
            cv[t] = 0.0;
    }
    /* 4. f = g + k_h max(h, yaw term); unreachable cells (h = inf) dropped. */
    const double pi = 3.141592653589793, two_pi = 6.283185307179586;
    int64_t k = 0;
    for (int64_t t = 0; t < m; ++t) {
        double dyaw = fabs(pymod((e->goal_yaw - thv[t]) + pi, two_pi) - pi) * e->inv_yaw_rate;
        double f = gv[t] + e->k_h * dmax(e->h2d[cellv[t]], dyaw);
        if (!isfinite(f))
            continue;
        sel[k] = sel[t];
        keyv[k] = keyv[t];
        gv[k] = gv[t];
        fv[k] = f;
        cv[k] = cv[t];
        xv[k] = xv[t];
        yv[k] = yv[t];
        thv[k] = thv[t];
        blocked[k] = cv[t] <= 0.0;
        ++k;
    }
    m = k;
    if (m == 0)
        return 0;
    /* 5. One successor per cell (the cheapest, not-likely-blocked first), in key order when any
     * cell was claimed twice; then the batch sorted by f (stable). */
    for (int64_t t = 0; t < m; ++t)
        order[t] = t;
    batch_view view = {keyv, aware ? blocked : 0, gv, fv};
    int64_t n_keep = m;
    if (m > 1) {
        merge_sort(order, tmp, m, less_cell, &view);
        int dup = 0;
        for (int64_t t = 1; t < m && !dup; ++t)
            dup = keyv[order[t]] == keyv[order[t - 1]];
        if (dup) {
            n_keep = 0;
            for (int64_t t = 0; t < m; ++t)
                if (t == 0 || keyv[order[t]] != keyv[order[t - 1]])
                    order[n_keep++] = order[t];
        } else {
            for (int64_t t = 0; t < m; ++t)
                order[t] = t;
        }
    }
    for (int64_t t = 0; t < n_keep; ++t)
        e->best_g[keyv[order[t]]] = gv[order[t]];
    merge_sort(order, tmp, n_keep, less_f, &view);
    /* 6. Append them to the node store (planner.search._Run._store). */
    const caws_footprint *f = e->fp;
    double clear_c = clearance_at(f, px + c * f->cen_x - s * f->cen_y, py + s * f->cen_x + c * f->cen_y);
    int64_t n_w = nd->n_wheels;
    for (int64_t t = 0; t < n_keep; ++t) {
        int64_t j = order[t], r = sel[j], a = a0 + t;
        nd->pose[3 * a] = xv[j];
        nd->pose[3 * a + 1] = yv[j];
        nd->pose[3 * a + 2] = thv[j];
        for (int64_t w = 0; w < n_w; ++w) {
            nd->steer[a * n_w + w] = ed->steer[r * n_w + w];
            nd->dflag[a * n_w + w] = ed->dflag[r * n_w + w];
        }
        for (int64_t w = 0; w <= n_w; ++w)
            nd->rate[a * (n_w + 1) + w] = ed->rate[r * (n_w + 1) + w];
        nd->g[a] = gv[j];
        nd->dt[a] = ed->dt[r];
        nd->wait[a] = ed->wait[r];
        nd->parent[a] = parent;
        nd->prim[a] = r;
        nd->phase[a] = phase_i + (ed->stop[r] ? 1 : 0);
        nd->key[a] = keyv[j];
        nd->verified[a] = clear_c >= sweep_radius[r];
        nd->floored[a] = clear_c >= sweep_radius[r] + e->minimum;
        nd->clear[a] = cv[j];
        out_f[t] = fv[j];
    }
    return n_keep;
}

/* ------------------------------------------------------------------------------------------------
 * Single-source shortest paths on the heuristic's 8-connected grid (planner.grid_dijkstra): Dijkstra
 * with a binary heap (lazy deletion). `w` holds the 8 direction weight arrays (rows x cols each, in
 * planner.grid_dijkstra.DIRECTIONS order, inf: no edge): w[k][v] is the weight between v and
 * v + DIRECTIONS[k]. A cell v is relaxed from a settled neighbour u = v + DIRECTIONS[k] with
 * fl(d(u) + w[k][v]), the same sum as the NumPy relaxation, so the fixpoint, the minimum over paths
 * of their left-to-right float sums, is the same bits. `dist` (rows x cols) comes back with inf where
 * unreachable. Returns 0, or -1 when the heap cannot be allocated.
 */
typedef struct {
    double d;
    int64_t v;
} heap_item;

static void heap_push(heap_item *h, int64_t *n, double d, int64_t v) {
    int64_t i = (*n)++;
    while (i > 0) {
        int64_t p = (i - 1) / 2;
        if (!(d < h[p].d))
            break;
        h[i] = h[p];
        i = p;
    }
    h[i].d = d;
    h[i].v = v;
}

static heap_item heap_pop(heap_item *h, int64_t *n) {
    heap_item top = h[0], last = h[--(*n)];
    int64_t i = 0, m = *n;
    for (;;) {
        int64_t l = 2 * i + 1, r = l + 1, k = i;
        double dk = last.d;
        if (l < m && h[l].d < dk) {
            k = l;
            dk = h[l].d;
        }
        if (r < m && h[r].d < dk)
            k = r;
        if (k == i)
            break;
        h[i] = h[k];
        i = k;
    }
    if (m > 0)
        h[i] = last;
    return top;
}

int64_t caws_grid_dijkstra(const double *w, int64_t rows, int64_t cols, int64_t src_r, int64_t src_c,
                           double *dist) {
    static const int dr[8] = {0, 1, 1, 1, 0, -1, -1, -1};
    static const int dc[8] = {1, 0, 1, -1, -1, 0, -1, 1};
    int64_t n_cells = rows * cols, n = 0;
    int64_t cap = n_cells + 64; /* grown on demand; the bound is 8 n_cells + 1 pushes */
    heap_item *heap = malloc((size_t)cap * sizeof(heap_item));
    if (!heap)
        return -1;
    for (int64_t i = 0; i < n_cells; ++i)
        dist[i] = INFINITY;
    dist[src_r * cols + src_c] = 0.0;
    heap_push(heap, &n, 0.0, src_r * cols + src_c);
    while (n > 0) {
        heap_item it = heap_pop(heap, &n);
        int64_t u = it.v;
        if (it.d != dist[u])
            continue; /* a stale entry */
        int64_t ur = u / cols, uc = u % cols;
        for (int k = 0; k < 8; ++k) {
            /* v with v + DIRECTIONS[k] = u */
            int64_t vr = ur - dr[k], vc = uc - dc[k];
            if (vr < 0 || vr >= rows || vc < 0 || vc >= cols)
                continue;
            int64_t v = vr * cols + vc;
            double wk = w[k * n_cells + v];
            if (!(wk < INFINITY))
                continue;
            double nd = it.d + wk;
            if (nd < dist[v]) {
                dist[v] = nd;
                if (n == cap) {
                    heap_item *bigger = realloc(heap, (size_t)(2 * cap) * sizeof(heap_item));
                    if (!bigger) {
                        free(heap);
                        return -1;
                    }
                    heap = bigger;
                    cap *= 2;
                }
                heap_push(heap, &n, nd, v);
            }
        }
    }
    free(heap);
    return 0;
}

/* DistanceField.clearance of n points given as (n, 2) world coordinates: value − offset at each. */
void caws_field_clearance(const caws_footprint *f, const double *xy, int64_t n, double *out) {
    for (int64_t i = 0; i < n; ++i)
        out[i] = clearance_at(f, xy[2 * i], xy[2 * i + 1]);
}

/* planner.verify._clearance: per pose (m, 3) the smallest clearance over body points q (n, 2)
 * placed at it (c, s: the poses' cos and sin, from NumPy), in the order NumPy transforms them. */
void caws_field_pose_min(const caws_footprint *f, const double *poses, const double *c, const double *s, int64_t m,
                         const double *q, int64_t n, double *out) {
    for (int64_t i = 0; i < m; ++i)
        out[i] = points_min(f, poses[3 * i], poses[3 * i + 1], c[i], s[i], q, NULL, n);
}

/* planner.corridor._free: per box (u0..u1 × v0..v1 in its frame at angle phi, c and s its cos and
 * sin), whether every centre of its nu × nv covering cells has clearance ≥ need; the cell centres
 * are computed as corridor._grid_points computes them. Stops at a box's first failing centre. */
void caws_boxes_free(const caws_footprint *f, const double *u0, const double *u1, const double *v0, const double *v1,
                     const double *c, const double *s, const int64_t *nu, const int64_t *nv, int64_t m, double need,
                     uint8_t *out) {
    for (int64_t i = 0; i < m; ++i) {
        double du = u1[i] - u0[i], dv = v1[i] - v0[i];
        double fu = (double)nu[i], fv = (double)nv[i];
        uint8_t ok = 1;
        for (int64_t a = 0; a < nu[i] && ok; ++a) {
            double uu = u0[i] + (((double)a + 0.5) / fu) * du;
            for (int64_t b = 0; b < nv[i]; ++b) {
                double vv = v0[i] + (((double)b + 0.5) / fv) * dv;
                if (!(clearance_at(f, c[i] * uu - s[i] * vv, s[i] * uu + c[i] * vv) >= need)) {
                    ok = 0;
                    break;
                }
            }
        }
        out[i] = ok;
    }
}
