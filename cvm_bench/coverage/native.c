/* The C kernels of the coverage maps' CPU cell loops; cvm_bench/coverage/native.py says what each
   one replaces, compiles this file on first use and loads it with ctypes.

   Plain C99, compiled with -O3 -ffp-contract=off and no -march flags: the library runs on any CPU of
   the architecture, and no compiler fuses a * b + c into one rounding (an FMA), so every float and
   double operation rounds as the numpy / torch code it stands in for does (the tests compare bit for
   bit). native.py declares the ctypes type of every parameter of every exported (non-static) function
   and checks the declarations against this file when it loads: a parameter added, removed, moved,
   renamed or retyped here without the same change there stops the load with an error naming it.
   Array sizes are the caller's contract (stated per function); nothing here allocates. */

#include <stdint.h>
#include <math.h>

/* For every (pose p, bin k) of P x B: the entries e in [start[g], start[g + 1]) of table group
   g = group[p * B + k] that are visible (key mode, keys != 0: keys[e] <= g * stride + min(hit, rng)
   in double; float mode: dist[e] <= hit), i.e. a prefix found by binary search; hit[p * hs + k] (hs:
   the row stride of hit). Each visible cell base[p] + off[e] is cleared in fog; new_cells[p] counts
   those that were 2. With di != 0, the cells of a pose whose sensor cell (ci[p], cj[p]) is off its grid
   (rows [0, h[p]), cols [0, w[p])) or one of whose hits is not finite are checked one by one, and
   those off the grid skipped (the cells of any other pose lie between the sensor and a wall). Whatever
   the inputs, a cell outside fog[0, fog_len) is never read or written (one compare per cell). */
void reveal_bins(int64_t P, int64_t B, const int64_t *group, const float *hit, int64_t hs, double rng,
                 double stride, const double *keys, const float *dist, const int64_t *start, const int32_t *off,
                 const int64_t *base, const int32_t *di, const int32_t *dj, const int64_t *ci,
                 const int64_t *cj, const int64_t *h, const int64_t *w, uint8_t *fog, int64_t fog_len,
                 int64_t *new_cells)
{
    const float rngf = (float)rng;
    for (int64_t p = 0; p < P; ++p) {
        int64_t fresh = 0;
        const int64_t b0 = base[p];
        int check = 0;
        if (di) {
            check = ci[p] < 0 || ci[p] >= h[p] || cj[p] < 0 || cj[p] >= w[p];
            for (int64_t k = 0; k < B && !check; ++k) check = !isfinite(hit[p * hs + k]);
        }
        for (int64_t k = 0; k < B; ++k) {
            const int64_t g = group[p * B + k];
            int64_t lo = start[g], hi = start[g + 1];
            const int64_t first = lo;
            const float hf = hit[p * hs + k];
            if (keys) {
                const float hc = hf > rngf ? rngf : hf;
                const double target = (double)g * stride + (double)hc;
                while (lo < hi) {
                    const int64_t mid = lo + ((hi - lo) >> 1);
                    if (keys[mid] <= target) lo = mid + 1; else hi = mid;
                }
            } else {
                while (lo < hi) {
                    const int64_t mid = lo + ((hi - lo) >> 1);
                    if (dist[mid] <= hf) lo = mid + 1; else hi = mid;
                }
            }
            if (check) {
                for (int64_t e = first; e < lo; ++e) {
                    const int64_t ii = ci[p] + di[e], jj = cj[p] + dj[e];
                    if (ii < 0 || ii >= h[p] || jj < 0 || jj >= w[p]) continue;
                    const int64_t c = b0 + off[e];
                    const uint8_t v = fog[c];
                    if (v) {
                        fog[c] = 0;
                        fresh += (v == 2);
                    }
                }
            } else {
                for (int64_t e = first; e < lo; ++e) {
                    const int64_t c = b0 + off[e];
                    if ((uint64_t)c >= (uint64_t)fog_len) continue;
                    const uint8_t v = fog[c];
                    if (v) {  /* most cells were seen before: leave their cache lines clean */
                        fog[c] = 0;
                        fresh += (v == 2);
                    }
                }
            }
        }
        new_cells[p] += fresh;
    }
}

/* The rays and table lookups of P poses, as cvm_bench.coverage.fog's numpy code computes them (the
   same double operations): the B bins of pose p's field of view, bin = (rint(yaw / dtheta) + sector[j])
   mod nb; rays (P, B + K, 6) float32 [x, y, z, cos, sin, 0] with the bin directions cos_t / sin_t first,
   then the K scan directions scan_cos / scan_sin (P, K); the sensor's cell (ci, cj) and quarter-cell
   sub-position from (x - ox) * inv_cell; group = sub * nb + bin (P, B); base = env_base + fl * hw +
   ci * wmax + cj. Positions and headings must be below 2^52 cells / bins in magnitude. */
static void polar_rays(int64_t P, int64_t B, int64_t K, const double *x, const double *y, const double *yaw,
                       const double *z, const double *ox, const double *oy, const int64_t *env_base, const int64_t *fl,
                       int64_t hw, int64_t wmax, double inv_cell, int64_t q, int64_t nb, double dtheta,
                       const int64_t *sector, const double *cos_t, const double *sin_t, const double *scan_cos,
                       const double *scan_sin, float *rays, int64_t *group, int64_t *base, int64_t *ci, int64_t *cj)
{
    const int64_t R = B + K;
    for (int64_t p = 0; p < P; ++p) {
        const int64_t centre = (int64_t)nearbyint(yaw[p] / dtheta);
        const double u = (x[p] - ox[p]) * inv_cell, v = (y[p] - oy[p]) * inv_cell;
        const double uf = floor(u), vf = floor(v);
        const int64_t sub = (int64_t)((v - vf) * (double)q) * (q * nb) + (int64_t)((u - uf) * (double)q) * nb;
        ci[p] = (int64_t)vf;
        cj[p] = (int64_t)uf;
        base[p] = env_base[p] + fl[p] * hw + ci[p] * wmax + cj[p];
        const float fx = (float)x[p], fy = (float)y[p], fz = (float)z[p];
        float *ray = rays + p * R * 6;
        for (int64_t j = 0; j < R; ++j) {
            ray[6 * j] = fx;
            ray[6 * j + 1] = fy;
            ray[6 * j + 2] = fz;
            ray[6 * j + 5] = 0.0f;
        }
        for (int64_t j = 0; j < B; ++j) {
            int64_t b = (centre + sector[j]) % nb;
            if (b < 0) b += nb;
            group[p * B + j] = sub + b;
            ray[6 * j + 3] = (float)cos_t[b];
            ray[6 * j + 4] = (float)sin_t[b];
        }
        for (int64_t k = 0; k < K; ++k) {
            ray[6 * (B + k) + 3] = (float)scan_cos[p * K + k];
            ray[6 * (B + k) + 4] = (float)scan_sin[p * K + k];
        }
    }
}

/* The per-step path of the reference (pose p in env p): checks, sensor heights, then polar_rays.
   ray_z: (P, F) scene z of each env's floors (NaN past its floors); z: (P) out. Returns 0; 1 when a
   position or heading is not finite or not below 1e9 in magnitude, 2 when a floor is not one of its
   plan's (nothing is written past the checks: the caller's general path then raises or copes). */
int64_t step_rays(int64_t P, int64_t B, int64_t K, const double *x, const double *y, const double *yaw,
                  const int64_t *fl, const double *ray_z, int64_t F, double *z, const double *ox, const double *oy,
                  const int64_t *env_base, int64_t hw, int64_t wmax, double inv_cell, int64_t q, int64_t nb,
                  double dtheta, const int64_t *sector, const double *cos_t, const double *sin_t,
                  const double *scan_cos, const double *scan_sin, float *rays, int64_t *group, int64_t *base,
                  int64_t *ci, int64_t *cj)
{
    for (int64_t p = 0; p < P; ++p) {
        if (!(fabs(x[p]) < 1e9 && fabs(y[p]) < 1e9 && fabs(yaw[p]) < 1e9)) return 1;
        if (fl[p] < 0 || fl[p] >= F || isnan(ray_z[p * F + fl[p]])) return 2;
    }
    for (int64_t p = 0; p < P; ++p) z[p] = ray_z[p * F + fl[p]];
    polar_rays(P, B, K, x, y, yaw, z, ox, oy, env_base, fl, hw, wmax, inv_cell, q, nb, dtheta, sector, cos_t,
               sin_t, scan_cos, scan_sin, rays, group, base, ci, cj);
    return 0;
}

/* After reveal_bins on the per-step path: revealed[p, fl[p]] += new_cells[p] (revealed (P, F)), area[p] =
   new_cells[p] * cell_area as float32 (computed in double, as numpy does), new_cells[p] = 0 again, and the
   K scan distances hit[p * hs + off + k] clipped to rng (NaN kept, as numpy.minimum) into scan (P, K). */
void finish_step(int64_t P, int64_t F, int64_t *new_cells, const int64_t *fl, int64_t *revealed, double cell_area,
                 float *area, const float *hit, int64_t hs, int64_t off, int64_t K, double rng, float *scan)
{
    const float rf = (float)rng;
    for (int64_t p = 0; p < P; ++p) {
        revealed[p * F + fl[p]] += new_cells[p];
        area[p] = (float)((double)new_cells[p] * cell_area);
        new_cells[p] = 0;
        for (int64_t k = 0; k < K; ++k) {
            const float h = hit[p * hs + off + k];
            scan[p * K + k] = (h < rf || isnan(h)) ? h : rf;
        }
    }
}

/* The distances along the R rays (directions c[r], s[r]) from (px, py) to the nearest of the M boxes bx
   [x0, y0, x1, y1] (NaN rows never hit; inf: none; 0 when the ray starts inside a box) into o: the
   operations of kernels.slab_distances, float32, in its order. ic, is: R floats of work each. The inner
   loop runs over rays, so the compiler vectorises it. */
static void cast_rays(int64_t R, int64_t M, float px, float py, const float *c, const float *s, const float *bx,
                      float *o, float *ic, float *is)
{
    const float tiny = 1e-12f;
    for (int64_t r = 0; r < R; ++r) {
        ic[r] = 1.0f / (fabsf(c[r]) < tiny ? tiny : c[r]);
        is[r] = 1.0f / (fabsf(s[r]) < tiny ? tiny : s[r]);
        o[r] = INFINITY;
    }
    for (int64_t m = 0; m < M; ++m) {
        const float *b = bx + 4 * m;
        if (isnan(b[0]) || isnan(b[1]) || isnan(b[2]) || isnan(b[3])) continue;
        const float x0 = b[0] - px, x1 = b[2] - px, y0 = b[1] - py, y1 = b[3] - py;
        for (int64_t r = 0; r < R; ++r) {
            const float tx0 = x0 * ic[r], tx1 = x1 * ic[r], ty0 = y0 * is[r], ty1 = y1 * is[r];
            float near = tx0 < tx1 ? tx0 : tx1, far = tx0 > tx1 ? tx0 : tx1;
            const float ymax = ty0 > ty1 ? ty0 : ty1, ymin = ty0 < ty1 ? ty0 : ty1;
            far = ymax < far ? ymax : far;
            near = ymin > near ? ymin : near;
            near = near < 0.0f ? 0.0f : near;
            const float d = near <= far ? near : INFINITY;
            o[r] = d < o[r] ? d : o[r];
        }
    }
}

/* Distance along each of P x R rays (origin (px[p], py[p]), direction (cs, sn)[p * R + r]) to the
   nearest of the M boxes [x0, y0, x1, y1] of boxes[p] (NaN rows never hit; inf: none), 0 when the
   ray starts inside a box: kernels.slab_distances, float32, the same operations in the same order.
   work: 2 R floats. */
void slab_cast(int64_t P, int64_t R, int64_t M, const float *px, const float *py, const float *cs,
               const float *sn, const float *boxes, float *out, float *work)
{
    for (int64_t p = 0; p < P; ++p)
        cast_rays(R, M, px[p], py[p], cs + p * R, sn + p * R, boxes + p * M * 4, out + p * R, work, work + R);
}

/* slab_cast against the M boxes of floor fl[p] of walls (P, F, M, 4) for pose p (the caller checks
   0 <= fl[p] < F). */
void floor_cast(int64_t P, int64_t R, int64_t F, int64_t M, const float *px, const float *py, const int64_t *fl,
                const float *cs, const float *sn, const float *walls, float *out, float *work)
{
    for (int64_t p = 0; p < P; ++p)
        cast_rays(R, M, px[p], py[p], cs + p * R, sn + p * R, walls + (p * F + fl[p]) * M * 4, out + p * R, work,
                  work + R);
}

/* TorchCoverage._reveal on the CPU, one pose at a time, with the operations of its torch code (float64
   poses, float32 rays and distances; tests/coverage/test_native.py holds the two together). For pose p:
   - the B bins of its field of view, bin = (rint(yaw / dtheta) mod nb) + sector[j] wrapped once into
     [0, nb) (sector: offsets in (-nb, nb)), their directions from the float32 tables cos_t / sin_t (nb),
     then the K scan directions scan_cs / scan_sn (P, K);
   - the B + K rays cast from ((float) x, (float) y) against the M boxes of floor fl[p] of walls
     (P, F, M, 4), as floor_cast; the K scan distances, raw, into scan (P, K);
   - each bin's distance: 0 when not finite (no wall), clipped to (float) rng, times 0 when the sensor
     is off its grid (u = (x - ox) * inv_cell, v likewise, outside [0, shape[1]) x [0, shape[0])); the
     visible prefix of table group sub * nb + bin (sub from the quarter-cell position, as polar_rays;
     dist <= distance, as reveal_bins in float mode) cleared in fog at base = env_base + fl * h * w +
     clamp(floor(v), 0, h - 1) * w + clamp(floor(u), 0, w - 1) (a cell outside fog[0, fog_len) skipped);
   - new_cells[p]: the newly seen floor cells (fog value 2), also added to revealed[p * F + fl[p]].
   origin (P, 2) x, y and shape (P, 2) rows, cols of each grid; the caller checks 0 <= fl[p] < F.
   Returns 0; 1, with nothing written, when a position or heading is not below 1e9 in magnitude (the
   caller's torch code then runs). work: 5 (B + K) floats. */
int64_t torch_reveal(int64_t P, int64_t B, int64_t K, const double *x, const double *y, const double *yaw,
                     const int64_t *fl, const double *origin, const int64_t *shape, const int64_t *env_base, int64_t F,
                     int64_t h, int64_t w, int64_t M, const float *walls, int64_t nb, double dtheta,
                     const int64_t *sector, const float *cos_t, const float *sin_t, const float *scan_cs,
                     const float *scan_sn, double inv_cell, int64_t q, double rng, const float *dist,
                     const int64_t *start, const int32_t *off, uint8_t *fog, int64_t fog_len, int64_t *new_cells,
                     int64_t *revealed, float *scan, float *work)
{
    for (int64_t p = 0; p < P; ++p)
        if (!(fabs(x[p]) < 1e9 && fabs(y[p]) < 1e9 && fabs(yaw[p]) < 1e9)) return 1;
    const int64_t R = B + K;
    const float rngf = (float)rng;
    float *cs = work, *sn = work + R, *o = work + 2 * R, *ic = work + 3 * R, *is = work + 4 * R;
    for (int64_t p = 0; p < P; ++p) {
        int64_t centre = (int64_t)nearbyint(yaw[p] / dtheta) % nb;
        if (centre < 0) centre += nb;
        const double u = (x[p] - origin[2 * p]) * inv_cell, v = (y[p] - origin[2 * p + 1]) * inv_cell;
        const double uf = floor(u), vf = floor(v);
        const int64_t sub = (int64_t)((v - vf) * (double)q) * (q * nb) + (int64_t)((u - uf) * (double)q) * nb;
        const float inside = u >= 0 && v >= 0 && u < (double)shape[2 * p + 1] && v < (double)shape[2 * p];
        int64_t ci = (int64_t)vf, cj = (int64_t)uf;
        ci = ci < 0 ? 0 : (ci > h - 1 ? h - 1 : ci);
        cj = cj < 0 ? 0 : (cj > w - 1 ? w - 1 : cj);
        const int64_t b0 = env_base[p] + fl[p] * (h * w) + ci * w + cj;
        for (int64_t j = 0; j < B; ++j) {
            int64_t b = centre + sector[j];
            b = b < 0 ? b + nb : (b >= nb ? b - nb : b);
            cs[j] = cos_t[b];
            sn[j] = sin_t[b];
        }
        for (int64_t k = 0; k < K; ++k) {
            cs[B + k] = scan_cs[p * K + k];
            sn[B + k] = scan_sn[p * K + k];
        }
        cast_rays(R, M, (float)x[p], (float)y[p], cs, sn, walls + (p * F + fl[p]) * M * 4, o, ic, is);
        for (int64_t k = 0; k < K; ++k) scan[p * K + k] = o[B + k];
        int64_t fresh = 0;
        for (int64_t j = 0; j < B; ++j) {
            int64_t b = centre + sector[j];
            b = b < 0 ? b + nb : (b >= nb ? b - nb : b);
            float hf = isfinite(o[j]) ? o[j] : 0.0f;
            hf = (hf > rngf ? rngf : hf) * inside;
            const int64_t g = sub + b;
            int64_t lo = start[g], hi = start[g + 1];
            const int64_t first = lo;
            while (lo < hi) {
                const int64_t mid = lo + ((hi - lo) >> 1);
                if (dist[mid] <= hf) lo = mid + 1; else hi = mid;
            }
            for (int64_t e = first; e < lo; ++e) {
                const int64_t c = b0 + off[e];
                if ((uint64_t)c >= (uint64_t)fog_len) continue;
                const uint8_t f = fog[c];
                if (f) {
                    fog[c] = 0;
                    fresh += (f == 2);
                }
            }
        }
        new_cells[p] = fresh;
        revealed[p * F + fl[p]] += fresh;
    }
    return 0;
}
