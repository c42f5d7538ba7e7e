/* The rover's motion (cvm_bench/sim/rover_dynamics.py, RoverDynamics.step) as one C loop per env:
   cvm_bench/sim/rover_native.py compiles this file on first use, loads it with ctypes and says why.

   Every formula is the torch code's, term for term, in float32 and in the torch code's order of
   operations: each Python constant reaches this file already rounded to float as torch rounds it (the
   bindings compute them from the same Python expressions), and the literals here are written
   (float)<double> for the same reason. What torch does not fix by its formulas is reproduced too:
   - a sum over box slots or ring points (Tensor.sum(0) of a (B, N) tensor) adds in the order of
     torch's CPU cascade sum, which depends on the env's column and on N (tsum below);
   - min / max / argmax over slots take the first of equal values, torch.topk(2) the one std::nth_element
     leaves (top2 below): a corner pressed into two walls at the force limit gives equal forces;
   - the padding slots of the cell lists keep their places, so slot positions match.
   Work whose every term torch computes as an exact zero is skipped (no box near, no push into a wall, no
   weight on a support): the results are torch's (at most the sign of a zero differs).
   What still differs is the last bit of sin, cos, log, atan2 and pow (torch evaluates long vectors with
   SLEEF, this file with libm): agreement to float32 rounding, not bit for bit.

   Plain C99 with -ffp-contract=off (no fused multiply-add: each product rounds as torch's does).
   Nothing here allocates: per-env scratch lives in the caller's work buffers. */

#include <stdint.h>
#include <math.h>

/* torch.maximum / minimum / clamp: NaN-propagating */
static inline float tmax(float a, float b) { return (a > b || a != a) ? a : b; }
static inline float tmin(float a, float b) { return (a < b || a != a) ? a : b; }
static inline float relu(float a) { return tmax(a, 0.0f); }
static inline float sgn(float a) { return (float)((a > 0.0f) - (a < 0.0f)); }

/* torch.remainder of floats: fmod, moved to the divisor's sign */
static inline float tremainder(float a, float b)
{
    float m = fmodf(a, b);
    if (m != 0.0f && ((b < 0.0f) != (m < 0.0f))) m += b;
    return m;
}

/* ---------------------------------------------------------------- torch's CPU sum over dim 0
   SumKernel.cpp's cascade_sum, per output column: multi_row_sum adds a column in order, folding every
   16 terms into a second level (and every 256 into a third ...); row_sum interleaves four of those
   (terms 0, 4, 8, ... / 1, 5, ...) and adds the partials; a single column (N == 1) is an inner reduction,
   lane by lane of the vector width. Which one a column gets depends on its index and on N. */
static float ms_sum(const float *a, int64_t stride, int64_t n)
{
    int lp = 0;
    while (((int64_t)1 << lp) < n) ++lp;  /* ceil(log2(n)) */
    lp = lp / 4 > 4 ? lp / 4 : 4;
    const int64_t step = (int64_t)1 << lp, mask = step - 1;
    float acc[4] = {0.0f, 0.0f, 0.0f, 0.0f};
    int64_t i = 0;
    while (i + step <= n) {
        for (int64_t j = 0; j < step; ++j, ++i) acc[0] += a[i * stride];
        for (int j = 1; j < 4; ++j) {
            acc[j] += acc[j - 1];
            acc[j - 1] = 0.0f;
            if ((i & (mask << (j * lp))) != 0) break;
        }
    }
    for (; i < n; ++i) acc[0] += a[i * stride];
    for (int j = 1; j < 4; ++j) acc[0] += acc[j];
    return acc[0];
}

static float row_sum(const float *a, int64_t stride, int64_t n)
{
    const int64_t m = n / 4;
    float p[4];
    for (int k = 0; k < 4; ++k) p[k] = ms_sum(a + k * stride, 4 * stride, m);
    for (int64_t i = 4 * m; i < n; ++i) p[0] += a[i * stride];
    for (int k = 1; k < 4; ++k) p[0] += p[k];
    return p[0];
}

/* a[0 .. n) summed as column `col` of an (n, N) tensor's sum(0); vs: torch's float vector width */
static float tsum(const float *a, int64_t n, int64_t col, int64_t N, int64_t vs)
{
    if (N == 1) {
        if (n < vs) return row_sum(a, 1, n);
        const int64_t m = n / vs;
        float acc = 0.0f;
        for (int64_t i = m * vs; i < n; ++i) acc += a[i];
        for (int64_t l = 0; l < vs; ++l) acc += row_sum(a + l, vs, m);
        return acc;
    }
    const int64_t block = N >= vs ? 4 * vs : 4;  /* columns summed by multi_row_sum, in whole blocks */
    return col < (N / block) * block ? ms_sum(a, 1, n) : row_sum(a, 1, n);
}

/* ---------------------------------------------------------------- torch.topk(k = 2) over slots
   torch's CPU topk with 64 k > n runs std::nth_element(q, q + 1, q + n, greater) on (value, slot)
   pairs: libstdc++'s introselect (median-of-three partitions while more than 3 are left, then an
   insertion sort); q[0], q[1] are the answer. Equal values end where that algorithm leaves them. */
static int greater(const float *v, int64_t a, int64_t b) { return v[a] > v[b]; }

static void top2(const float *v, int64_t n, int64_t *q, int64_t *j0, int64_t *j1)
{
    for (int64_t i = 0; i < n; ++i) q[i] = i;
    int64_t t;
#define SWAP(a, b) (t = q[a], q[a] = q[b], q[b] = t)
    if (n >= 128) {  /* torch's partial_sort branch: never met (a cell lists a few boxes); first of equals */
        int64_t a = 0, b = -1;
        for (int64_t i = 1; i < n; ++i) if (v[i] > v[a]) a = i;
        for (int64_t i = 0; i < n; ++i) if (i != a && (b < 0 || v[i] > v[b])) b = i;
        *j0 = a;
        *j1 = b;
        return;
    }
    int64_t first = 0, last = n, nth = 1;
    int depth = 0;
    for (int64_t s = n; s > 1; s >>= 1) ++depth;
    depth *= 2;
    while (last - first > 3 && depth > 0) {  /* (the depth limit, never reached below 128 slots in practice) */
        --depth;
        const int64_t mid = first + (last - first) / 2, a = first + 1, b = mid, c = last - 1;
        if (greater(v, q[a], q[b])) {
            if (greater(v, q[b], q[c])) SWAP(first, b);
            else if (greater(v, q[a], q[c])) SWAP(first, c);
            else SWAP(first, a);
        } else if (greater(v, q[a], q[c])) SWAP(first, a);
        else if (greater(v, q[b], q[c])) SWAP(first, c);
        else SWAP(first, b);
        int64_t lo = first + 1, hi = last;
        for (;;) {
            while (greater(v, q[lo], q[first])) ++lo;
            --hi;
            while (greater(v, q[first], q[hi])) --hi;
            if (!(lo < hi)) break;
            SWAP(lo, hi);
            ++lo;
        }
        if (lo <= nth) first = lo;
        else last = lo;
    }
#undef SWAP
    for (int64_t i = first + 1; i < last; ++i) {  /* insertion sort of [first, last) */
        const int64_t val = q[i];
        if (greater(v, val, q[first])) {
            for (int64_t k = i; k > first; --k) q[k] = q[k - 1];
            q[first] = val;
        } else {
            int64_t k = i;
            while (greater(v, val, q[k - 1])) {
                q[k] = q[k - 1];
                --k;
            }
            q[k] = val;
        }
    }
    *j0 = q[0];
    *j1 = n > 1 ? q[1] : -1;
}

/* ---------------------------------------------------------------- the model */
/* The float constants of rover_step's `consts`, in this order (rover_native.py checks its names against
   this list and computes each from the torch code's Python expression; see there). */
enum Const {
    RAD, RAD2, HEIGHT, TOUCH, CLEARANCE, STEP_HEIGHT, DT, H_IT, KX, KY, KW, MASS_X, FORCE_LIMIT, WEIGHT_G, G_DT,
    FF_RING, RING_N, DT_KX, WALL_FRICTION, WALL_LEVER, WALL_TRAVEL, VERTEX_LEVER, RAMP_VERTEX_LEVER, VERTEX_PHASE,
    VSTEP, VHALF, TWO_PI, FOUR_PI, CELL, N_CONSTS
};

typedef struct {
    int64_t N, vs, K, BW, BS, R, supports;
    float r[3], lim[3], logr[3], rit[3];
    float rad, rad2, height, touch, clearance, step_height, dt, h_it, it, kx, ky, kw, mass_x, force_limit,
        weight_g, g_dt, ff_ring, ring_n, dt_kx, wall_friction, wall_lever, wall_travel, vertex_lever,
        ramp_vertex_lever, vertex_phase, vstep, vhalf, two_pi, four_pi;
    const float *ring_x, *ring_y;
    const uint8_t *ramp_ay, *ramp_up;
    const float *ramp;  /* (8, R, N): s0 s1 u0 u1 zl zh slope edge */
} Model;

typedef struct {  /* one env's boxes for this control step and its scratch rows */
    int64_t i;
    const float *w;  /* (6, BW) x0 y0 z0 x1 y1 z1 */
    const float *s;  /* (5, BS) x0 y0 x1 y1 top */
    float *d, *nx, *ny, *normal, *fx, *fy, *tq, *hold, *t3;  /* BW each; t3: 3 K ring terms */
    int64_t *q;
} Env;

/* _drive for one axis a (0 x, 1 y, 2 yaw): displacement and end velocity of one substep */
static void drive(const Model *m, int a, float v0, float vt, float *disp, float *vend)
{
    const float r = m->r[a], lim = m->lim[a], it = m->it;
    const float delta = vt - v0;
    const float s = 1.0f - lim / tmax(fabsf(delta), (float)1e-12);
    float k = it, rk = m->rit[a];  /* the bound never binds: all iterations free, r^it */
    if (s > 0.0f) {
        k = tmin(tmax(floorf(logf(tmax(s, (float)1e-30)) / m->logr[a]), 0.0f), it);
        rk = powf(r, k);
    }
    const float sg = sgn(delta);
    const float free = k - r * (1.0f - rk) / (1.0f - r);
    *disp = m->h_it * (it * v0 + delta * free + sg * lim * (it - k));
    *vend = v0 + (k >= it ? delta * (1.0f - rk) : sg * lim);
}

/* _support: the resting height under the disc at (x, y) for a body at zref, and the ramp gradient */
static float support(const Model *m, const Env *e, float x, float y, float zref, float *gxo, float *gyo)
{
    *gxo = *gyo = 0.0f;
    if (!m->supports) return -INFINITY;
    const float top_ok = zref + m->clearance + m->step_height;
    const int64_t BS = m->BS;
    float hs = -INFINITY;
    for (int64_t b = 0; b < BS; ++b) {
        const float x0 = e->s[b], y0 = e->s[BS + b], x1 = e->s[2 * BS + b], y1 = e->s[3 * BS + b],
                    top = e->s[4 * BS + b];
        const float gx = relu(tmax(x0 - x, x - x1)), gy = relu(tmax(y0 - y, y - y1));
        const float v = (gx * gx + gy * gy < m->rad2 && top <= top_ok) ? top : -INFINITY;
        if (b == 0 || !(v <= hs)) hs = v;
    }
    if (m->R == 0) return hs - m->clearance;
    const int64_t R = m->R, N = m->N, i = e->i, plane = R * N;
    float best = -INFINITY, slope_j = 0.0f;
    int ay_j = 0;
    for (int64_t r = 0; r < R; ++r) {
        const int64_t o = r * N + i;
        const int ay = m->ramp_ay[o] != 0, up = m->ramp_up[o] != 0;
        const float s0 = m->ramp[o], s1 = m->ramp[plane + o], u0 = m->ramp[2 * plane + o],
                    u1 = m->ramp[3 * plane + o], zl = m->ramp[4 * plane + o], slope = m->ramp[6 * plane + o];
        const float s = ay ? y : x, u = ay ? x : y;
        const float du = fabsf(u - tmax(tmin(u, u1), u0));
        const float reach = sqrtf(relu(m->rad2 - du * du));
        const float rim = up ? s + reach : s - reach;
        const float srim = tmax(tmin(rim, s1), s0);
        const float hr = zl + slope * (srim - (up ? s0 : s1));
        const int over = du < m->rad && s + reach > s0 && s - reach < s1 && hr <= top_ok;
        const float v = over ? hr : -INFINITY;
        if (r == 0 || !(v <= best)) {
            best = v;
            slope_j = srim == rim ? slope : 0.0f;
            ay_j = ay;
        }
    }
    if (!(best > hs)) slope_j = 0.0f;
    *gxo = ay_j ? 0.0f : slope_j;
    *gyo = ay_j ? slope_j : 0.0f;
    return tmax(hs, best) - m->clearance;
}

/* _vertex_torque: the yaw torque of a contact force pushing the body away from direction (cx, cy), applied at
   the sides-gon's vertex nearest that direction */
static inline float vertex_torque(const Model *m, float yaw, float cx, float cy, float force, float lever)
{
    const float phi = tremainder(yaw + m->vertex_phase - atan2f(cy, cx) + m->vhalf, m->vstep) - m->vhalf;
    return lever * force * sinf(phi);
}

/* _contact_force */
static inline float contact_force(const Model *m, float vtx, float vty, float nx, float ny)
{
    const float into = relu(-(vtx * nx + vty * ny)) * m->kx;
    return tmin(into, (1.0f / tmax(tmax(fabsf(nx), fabsf(ny)), (float)1e-6)) * m->force_limit);
}

/* _walls_at for every slot (zh, zc: the body's collision height z + height, z + clearance). Only a box
   nearer than `touch` ever counts (a push-out needs d < rad, a contact force d < touch; the nearest slot's
   normal only enters multiplied by a zero otherwise): the others read d = inf, normal 0, which leaves
   every result as torch's. The near ones get torch's d = d2 rsqrt(d2), n = (dx, dy) rsqrt(d2) (its rsqrt is
   1 / sqrt, two roundings). Returns how many are near. */
static int64_t walls_at(const Model *m, Env *e, float x, float y, float zh, float zc)
{
    const int64_t BW = m->BW;
    const float *w = e->w;
    const float far2 = (float)(0.25 * 0.25);  /* > touch^2 by a margin no rounding of dx * dx + dy * dy crosses */
    int64_t near = 0;
    for (int64_t b = 0; b < BW; ++b) {
        e->d[b] = INFINITY;
        e->nx[b] = e->ny[b] = 0.0f;
        if (!(w[2 * BW + b] < zh && w[5 * BW + b] > zc)) continue;
        const float dx = x - tmin(tmax(x, w[b]), w[3 * BW + b]);  /* torch.clamp(x, x0, x1) */
        const float dy = y - tmin(tmax(y, w[BW + b]), w[4 * BW + b]);
        const float d2 = dx * dx + dy * dy;
        if (!(d2 < far2)) continue;
        const float inv = 1.0f / sqrtf(tmax(d2, (float)1e-18));
        e->nx[b] = dx * inv;
        e->ny[b] = dy * inv;
        e->d[b] = d2 * inv;
        ++near;
    }
    return near;
}

/* _substep: q, v the env's qpos / qvel (4 each), updated; zs, gx, gy: the support, replaced by the new one */
static void substep(const Model *m, Env *e, const float vt[3], float q[4], float v[4], float *zs, float *gxp,
                    float *gyp)
{
    const int64_t BW = m->BW, K = m->K, N = m->N, vs = m->vs, i = e->i;
    const float x0 = q[0], y0 = q[1], z0 = q[2], yaw0 = q[3];
    const float v0x = v[0], v0y = v[1], vtx = vt[0], vty = vt[1];
    float dx, dy, dw, v1x, v1y, v1w;
    drive(m, 0, v[0], vt[0], &dx, &v1x);
    drive(m, 1, v[1], vt[1], &dy, &v1y);
    drive(m, 2, v[3], vt[2], &dw, &v1w);
    const float zs0 = *zs, gx = *gxp, gy = *gyp;
    const float weight = m->supports ? m->weight_g * ((zs0 > 0.0f && z0 - zs0 < (float)1e-3) ? 1.0f : 0.0f) : 0.0f;
    if (weight != 0.0f) {  /* resting on a support: the ramp's push-back and the ring's friction (else all zeros) */
        dx = dx - weight * gx * m->dt / m->kx;
        dy = dy - weight * gy * m->dt / m->ky;
        const int ramp = gx != 0.0f || gy != 0.0f;
        const float gn = tmax(sqrtf(gx * gx + gy * gy), (float)1e-12);
        float *tx = e->t3, *ty = e->t3 + K, *tw = e->t3 + 2 * K;
        for (int64_t k = 0; k < K; ++k) {
            const float rx = ramp ? gx / gn * m->rad : m->ring_x[k];
            const float ry = ramp ? gy / gn * m->rad : m->ring_y[k];
            const float sx = dx - dw * ry, sy = dy + dw * rx;
            const float sl = tmax(sqrtf(sx * sx + sy * sy), (float)1e-12);
            const float travel = m->ring_n * (m->dt_kx + (rx * rx + ry * ry) * m->dt / m->kw);
            const float f = tmin(m->ff_ring * weight, sl / travel) / sl;
            tx[k] = f * sx;
            ty[k] = f * sy;
            tw[k] = f * (rx * sy - ry * sx);
        }
        const float sx = tsum(tx, K, i, N, vs), sy = tsum(ty, K, i, N, vs), sw = tsum(tw, K, i, N, vs);
        dx = dx - sx * m->dt / m->kx;
        dy = dy - sy * m->dt / m->ky;
        dw = dw - sw * m->dt / m->kw;
        /* the ramp's push-back at its rim's vertex (off a ramp its force is 0: the term adds a zero) */
        if (ramp) dw = dw + vertex_torque(m, yaw0, gx, gy, weight * gn, m->ramp_vertex_lever) * m->dt / m->kw;
    }
    /* _push_out, two passes; d, nx, ny keep the last pass's geometry (before its push) */
    const float zh = z0 + m->height, zc = z0 + m->clearance;
    float x = x0 + dx, y = y0 + dy, vx = v1x, vy = v1y;
    for (int pass = 0; pass < 2; ++pass) {
        if (walls_at(m, e, x, y, zh, zc) == 0) break;  /* nothing near: no push, no contact */
        int64_t j = 0;
        for (int64_t b = 1; b < BW; ++b) if (e->d[b] < e->d[j]) j = b;  /* first of equal minima */
        const float pen = relu(m->rad - e->d[j]), n1 = e->nx[j], n2 = e->ny[j];
        if (!(pen > 0.0f)) break;  /* torch adds zeros: (x, y, vx, vy) stay; a next pass would see the same */
        const float force = contact_force(m, vtx, vty, n1, n2);
        float impulse = m->mass_x * relu(-(v0x * n1 + v0y * n2)) + force * m->dt;
        impulse = tmin(impulse, pen * m->kx);
        const float ax = fabsf(n1) >= fabsf(n2) ? 1.0f : 0.0f;  /* the joint nearest the normal: x (1) or y (0) */
        const float na = n1 * ax + n2 * (1.0f - ax);
        const float rest = relu(pen - impulse / m->kx) / na;
        x = x + impulse * n1 / m->kx + rest * ax;
        y = y + impulse * n2 / m->ky + rest * (1.0f - ax);
        const float give = tmin(force, impulse / m->dt);
        vx = vx + give * n1 / m->kx;
        vy = vy + give * n2 / m->ky;
        const float vn = tmin(vx * n1 + vy * n2, 0.0f) / na;  /* torch's * (pen > 0): 1 here */
        vx = vx - vn * ax;
        vy = vy - vn * (1.0f - ax);
    }
    /* wall friction against the contact point's slide, and the touching vertex's turn. With no push into any
       box every term below is a zero (no force, no friction, no vertex torque): the body keeps its x, y, dw */
    float push = 0.0f;
    for (int64_t b = 0; b < BW; ++b) {
        e->normal[b] = contact_force(m, vtx, vty, e->nx[b], e->ny[b]) * (e->d[b] < m->touch ? 1.0f : 0.0f);
        push = tmax(push, e->normal[b]);
    }
    if (push != 0.0f) {
        const float mx = x - x0, my = y - y0, dwr = dw * m->rad;
        for (int64_t b = 0; b < BW; ++b) {
            const float nx = e->nx[b], ny = e->ny[b], normal = e->normal[b];
            const float mn = mx * nx + my * ny;
            const float sx = mx - mn * nx + dwr * ny, sy = my - mn * ny - dwr * nx;
            const float sl = tmax(sqrtf(sx * sx + sy * sy), (float)1e-12);
            const float f = tmin(m->wall_friction * normal, sl / m->wall_travel);
            const float fx = f * sx / sl, fy = f * sy / sl;
            e->fx[b] = fx;
            e->fy[b] = fy;
            e->tq[b] = nx * fy - ny * fx;
            e->hold[b] = m->wall_friction * normal - f;
        }
        const float torque = m->wall_lever * tsum(e->tq, BW, i, N, vs);
        int64_t j0, j1;
        top2(e->normal, BW, e->q, &j0, &j1);
        /* a contact of zero force adds a zero torque (its sign never reaches dw: sign(0) = 0) */
        float vterm[2] = {0.0f, 0.0f};
        const int64_t nk = BW < 2 ? BW : 2;
        for (int64_t k = 0; k < nk; ++k) {
            const int64_t j = k ? j1 : j0;
            if (e->normal[j] != 0.0f)
                vterm[k] = vertex_torque(m, yaw0, -e->nx[j], -e->ny[j], e->normal[j], m->vertex_lever);
        }
        const float vtx_t = tsum(vterm, nk, i, N, vs);
        int wedged = 0;
        for (int64_t b = 0; b < BW && !wedged; ++b)
            wedged = fabsf(e->nx[b] * e->ny[j0] - e->ny[b] * e->nx[j0]) > (float)0.3 && e->normal[b] > 0.0f;
        const float hold = wedged ? m->wall_lever * tsum(e->hold, BW, i, N, vs) : 0.0f;
        dw = dw + (torque + sgn(vtx_t) * relu(fabsf(vtx_t) - hold)) * m->dt / m->kw;
        x = x - tsum(e->fx, BW, i, N, vs) * m->dt / m->kx;
        y = y - tsum(e->fy, BW, i, N, vs) * m->dt / m->ky;
    }
    if (m->R > 0) {  /* _ramp_edge: the first ramp whose top edge the leading point crossed stops the body */
        const int64_t R = m->R, plane = R * N;
        for (int64_t r = 0; r < R; ++r) {
            const int64_t o = r * N + i;
            const int ay = m->ramp_ay[o] != 0;
            const float u0 = m->ramp[2 * plane + o], u1 = m->ramp[3 * plane + o], zhr = m->ramp[5 * plane + o],
                        edge = m->ramp[7 * plane + o];
            const float sa = ay ? y0 : x0, sb = ay ? y : x, u = ay ? x : y;
            const int fwd = sb > sa;
            const float lead = fwd ? m->rad : -m->rad;
            int hit = fwd ? (sa + lead < edge && sb + lead >= edge) : (sa + lead > edge && sb + lead <= edge);
            hit = hit && u > u0 - m->rad && u < u1 + m->rad && fabsf(z0 + m->clearance - zhr) < (float)0.1;
            if (hit) {
                const float stop = edge - lead;
                if (ay) {
                    y = stop;
                    vy = 0.0f;
                } else {
                    x = stop;
                    vx = 0.0f;
                }
                break;
            }
        }
    }
    /* height: gravity, then the support under the new disc (or the z limit 0) stops the fall */
    float vz = v[2] - m->g_dt;
    float z1 = z0 + vz * m->dt;
    const float zn = support(m, e, x, y, z0, gxp, gyp);
    const float zs1 = tmax(zn, 0.0f);
    if (z1 <= zs1) {
        vz = (zs1 - tmax(zs0, 0.0f)) / m->dt;
        z1 = zs1;
    }
    float yaw = yaw0 + dw;
    yaw = yaw - m->four_pi * ((yaw > m->two_pi ? 1.0f : 0.0f) - (yaw <= -m->two_pi ? 1.0f : 0.0f));
    *zs = zn;
    q[0] = x;
    q[1] = y;
    q[2] = z1;
    q[3] = yaw;
    v[0] = vx;
    v[1] = vy;
    v[2] = vz;
    v[3] = v1w;
}

/* One control step of N envs (RoverDynamics.step): qpos, qvel (N, 4) x y z yaw, updated in place; cmd (N, 2)
   body-frame v, omega. origin (N, 2), grid (N, 2) rows / cols, cell_base (N,): each env's cell grid (cells of
   side consts[CELL]) in the cell tables wall_cells (rows, BW) / slab_cells (rows, BS) of indices into walls (6, M) /
   slabs (5, S); supports: 0 skips the slab / ramp code (as the torch model's _supports). R ramp slots
   per env: ramp_ay, ramp_up (R, N) 0 / 1, ramp (8, R, N) s0 s1 u0 u1 zl zh slope edge. drive_r, drive_lim (3,):
   x, y, yaw drive constants; ring_x, ring_y (K,): the support ring; consts (n_consts = N_CONSTS): enum Const.
   vec_width: torch's float vector width (the order of its sums). work: >= 14 BW + 5 BS + 3 K floats;
   iwork: >= BW int64. Returns 0; -1: no slot in a cell list (BW or BS < 1), work too small or n_consts
   not N_CONSTS, nothing done; -2: a cell or box index outside its table, that env and the ones after it
   left as they were. */
int64_t rover_step(int64_t N, int64_t substeps, int64_t iterations, int64_t vec_width, float *qpos,
                   float *qvel, const float *cmd, const float *origin, const int64_t *grid, const int64_t *cell_base,
                   int64_t cell_rows, const int64_t *wall_cells, int64_t BW, const float *walls, int64_t M,
                   const int64_t *slab_cells, int64_t BS, const float *slabs, int64_t S, int64_t supports, int64_t R,
                   const uint8_t *ramp_ay, const uint8_t *ramp_up, const float *ramp, const float *drive_r,
                   const float *drive_lim, const float *ring_x, const float *ring_y, int64_t K,
                   const float *consts, int64_t n_consts, float *work, int64_t work_len, int64_t *iwork,
                   int64_t iwork_len)
{
    if (BW < 1 || BS < 1 || work_len < 14 * BW + 5 * BS + 3 * K || iwork_len < BW || n_consts != N_CONSTS)
        return -1;
    Model m = {0};
    m.N = N, m.vs = vec_width, m.K = K, m.BW = BW, m.BS = BS, m.R = R, m.supports = supports;
    const float it = (float)iterations;
    for (int a = 0; a < 3; ++a) {
        m.r[a] = drive_r[a];
        m.lim[a] = drive_lim[a];
        m.logr[a] = logf(drive_r[a]);
        m.rit[a] = powf(drive_r[a], it);
    }
    const float *c = consts, rad = c[RAD], height = c[HEIGHT], clearance = c[CLEARANCE], cell = c[CELL];
    m.rad = rad, m.rad2 = c[RAD2], m.height = height, m.touch = c[TOUCH], m.clearance = clearance;
    m.step_height = c[STEP_HEIGHT], m.dt = c[DT], m.h_it = c[H_IT], m.it = it, m.kx = c[KX], m.ky = c[KY];
    m.kw = c[KW], m.mass_x = c[MASS_X], m.force_limit = c[FORCE_LIMIT], m.weight_g = c[WEIGHT_G], m.g_dt = c[G_DT];
    m.ff_ring = c[FF_RING], m.ring_n = c[RING_N], m.dt_kx = c[DT_KX], m.wall_friction = c[WALL_FRICTION];
    m.wall_lever = c[WALL_LEVER], m.wall_travel = c[WALL_TRAVEL], m.vertex_lever = c[VERTEX_LEVER];
    m.ramp_vertex_lever = c[RAMP_VERTEX_LEVER], m.vertex_phase = c[VERTEX_PHASE], m.vstep = c[VSTEP];
    m.vhalf = c[VHALF], m.two_pi = c[TWO_PI], m.four_pi = c[FOUR_PI];
    m.ring_x = ring_x, m.ring_y = ring_y, m.ramp_ay = ramp_ay, m.ramp_up = ramp_up, m.ramp = ramp;

    float *wbox = work, *sbox = work + 6 * BW, *rows = sbox + 5 * BS;
    Env e = {0, wbox, sbox, rows, rows + BW, rows + 2 * BW, rows + 3 * BW, rows + 4 * BW, rows + 5 * BW,
             rows + 6 * BW, rows + 7 * BW, rows + 8 * BW, iwork};
    for (int64_t i = 0; i < N; ++i) {
        float q[4], v[4];
        for (int c = 0; c < 4; ++c) {
            q[c] = qpos[4 * i + c];
            v[c] = qvel[4 * i + c];
        }
        /* the controller's world-frame targets, from the yaw at the start of the control step */
        const float vt[3] = {cmd[2 * i] * cosf(q[3]), cmd[2 * i] * sinf(q[3]), cmd[2 * i + 1]};
        /* the cell under the body: its box lists hold every box reachable this control step */
        const float fc = floorf((q[0] - origin[2 * i]) / cell), fr = floorf((q[1] - origin[2 * i + 1]) / cell);
        const int64_t h = grid[2 * i], w = grid[2 * i + 1];
        /* clamped to the grid as torch clamps the int64 index (NaN: torch's INT64_MIN, column 0) */
        const int64_t col = fc >= 0.0f ? (fc < (float)w ? (int64_t)fc : w - 1) : 0;
        const int64_t row = fr >= 0.0f ? (fr < (float)h ? (int64_t)fr : h - 1) : 0;
        const int64_t flat = cell_base[i] + row * w + col;
        if (flat < 0 || flat >= cell_rows) return -2;
        for (int64_t b = 0; b < BW; ++b) {
            const int64_t k = wall_cells[flat * BW + b];
            if (k < 0 || k >= M) return -2;
            for (int c = 0; c < 6; ++c) wbox[c * BW + b] = walls[c * M + k];
        }
        for (int64_t b = 0; b < BS; ++b) {
            const int64_t k = slab_cells[flat * BS + b];
            if (k < 0 || k >= S) return -2;
            for (int c = 0; c < 5; ++c) sbox[c * BS + b] = slabs[c * S + k];
        }
        e.i = i;
        /* _rescue: a centre inside a box (a state set from outside) leaves through the nearest face */
        {
            const float x = q[0], y = q[1], z = q[2];
            float depth = -1.0f, exj = 0.0f, eyj = 0.0f;
            int64_t j = 0;
            for (int64_t b = 0; b < BW; ++b) {
                const float ex = tmin(x - wbox[b], wbox[3 * BW + b] - x);
                const float ey = tmin(y - wbox[BW + b], wbox[4 * BW + b] - y);
                const int at = wbox[2 * BW + b] < z + height && wbox[5 * BW + b] > z + clearance && ex >= 0.0f &&
                               ey >= 0.0f;
                const float val = at ? tmin(ex, ey) : -1.0f;
                if (b == 0 || !(val <= depth)) {
                    depth = val, j = b, exj = ex, eyj = ey;
                }
            }
            if (depth >= 0.0f) {
                const float out = depth + rad;
                const float nx = exj < eyj ? ((x - wbox[j] < wbox[3 * BW + j] - x) ? -1.0f : 1.0f) : 0.0f;
                const float ny = exj < eyj ? 0.0f : ((y - wbox[BW + j] < wbox[4 * BW + j] - y) ? -1.0f : 1.0f);
                q[0] = x + nx * out;
                q[1] = y + ny * out;
            }
        }
        float gx, gy;
        float zs = support(&m, &e, q[0], q[1], q[2], &gx, &gy);
        for (int64_t s = 0; s < substeps; ++s) substep(&m, &e, vt, q, v, &zs, &gx, &gy);
        for (int c = 0; c < 4; ++c) {
            qpos[4 * i + c] = q[c];
            qvel[4 * i + c] = v[c];
        }
    }
    return 0;
}
