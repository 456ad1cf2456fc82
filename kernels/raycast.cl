// Closest-hit ray query over a clbvh BVH: one work-item per ray, float32.
//
// The float64 twin of this kernel is clbvh/client/intersect.py (closest_hit); both run the
// same traversal with the same counters, so they can be compared ray by ray.
//
// Node layout (service/result.py): node_min/node_max are (N, 3) floats, left/right the
// children (-1 for a leaf), first/count a leaf's slots in prim_index, triangles (T, 3, 3).
//
// Tests used, and why:
//
//  * Ray-triangle: the WATERTIGHT test of Woop, Benthin and Wald, "Watertight
//    Ray/Triangle Intersection" (JCGT 2(1), 2013). The ray is mapped to +z by an axis
//    permutation and a shear; the edge functions U, V, W are evaluated in 2D on vertices
//    translated by the ray origin. A triangle is hit when U, V, W share a sign, zero
//    included. Neighbouring triangles evaluate their shared edge from the same two sheared
//    vertices, with swapped operands, so the two values are exact negatives: a ray through
//    an edge or a vertex hits at least one of the triangles around it. Möller-Trumbore
//    computes each triangle's barycentrics independently and leaks at edges. When an edge
//    function rounds to exactly 0 it is recomputed in double (if the device has cl_khr_fp64;
//    float*float is exact in double, so its sign is right), as the paper prescribes.
//    FP_CONTRACT is OFF: a fused multiply-add in U = Cx*By - Cy*Bx would round the two
//    products differently and break the exact negation between neighbours.
//
//  * Ray-box: a CONSERVATIVE slab test (pbrt-v4 Bounds3::IntersectP, after Ize, "Robust
//    BVH Ray Traversal", JCGT 2(2), 2013). Each slab distance (bound - o) * (1/d) carries
//    three roundings, so the far distance is scaled by 1 + 2*gamma(3) (covering the error
//    of the near and of the far side): a box that the exact float ray touches is never
//    culled, and so no hit that an exact computation would find is lost to the BVH.
//    A direction component of 0 would make (bound - o) * inf = NaN when the origin lies on
//    a slab plane; such axes are decided exactly by lo <= o <= hi instead. Components below
//    FLT_MIN are flushed to 0 first (1/d would overflow to inf for them). As a second line
//    of defence the interval updates are written "a > b ? a : b", which keep the old bound
//    when the new one is NaN (a NaN-propagating max would turn such a box into a miss).
//
//  * Zero-area triangles: for a ray through the supporting line of a collinear (or
//    point-like) triangle, U, V, W are rounding noise around 0 that may share a sign, det
//    is noise too and t = T / det lands anywhere on the ray. A triangle whose edge cross
//    product is exactly zero has no area and is never hit: a hit the sign test accepts is
//    dropped when zero_area() holds. zero_area() is an EXACT predicate on the triangle as
//    given (double TwoSum expansions; see there), so the twin, which evaluates the same
//    predicate differently, agrees with it. It runs only on accepted hits, not per test.
//
//  * Frame: the edge functions are products of two coordinates relative to the origin; in
//    float32 they overflow beyond ~2^64 (meshio accepts coordinates up to 2^100) and lose
//    their sign below ~1e-19 (products under FLT_MIN). So the query runs in a frame where
//    positions (triangle vertices, node boxes, ray origins) and t_max are multiplied by
//    `scale`, a power of two from the root box (client/intersect.py frame_scale: the root
//    box's largest extent becomes [0.5, 1)). Directions are not scaled, so every distance
//    in the frame is scale * t: out_t is in the frame and the host divides by scale in
//    double (exact). Multiplying by a power of two is exact unless a value leaves the float32
//    range, and keeping the products of scene-sized coordinates near 1 is what prevents
//    that. The node boxes are scaled like the triangles (rather than running the slab test
//    unscaled on the ray and converting best_t and the entry distances between frames at
//    every box): then all distances -- slab entries on the stack, triangle t, best_t --
//    live in one frame and compare directly, for 6 multiplies per box. Where a tiny bound
//    of a large scene rounds into the subnormals, the rounding is monotone, so a scaled box
//    still contains its scaled triangles (x <= y implies fl(x*s) <= fl(y*s)): the slab
//    test stays conservative.
//
// Build with -cl-fp32-correctly-rounded-divide-sqrt (service/raycast.py does): the gamma
// bound assumes correctly rounded 1/d, and OpenCL otherwise allows 2.5 ulp for division.
//
// Traversal: the root box is tested first; an interior node tests both children's boxes
// (node_visits += 2), continues with the nearer hit child (the first child on ties) and
// pushes the farther one with its entry distance. A popped entry whose entry distance
// exceeds the closest hit so far is dropped without testing again. A leaf tests all its
// triangles (tri_tests += count); a hit counts when 0 < t < best_t.
//
// Stack depth: at most one entry is pushed per interior node on the path from the root,
// and popping removes the entry that is descended into, so a tree of depth D needs at most
// D entries. The host builds with STACK_SIZE = MAX_DEPTH, the engine's depth cap
// (service/options.py); a deeper tree sets status[ray] = 1 (the host raises) instead of
// overflowing the stack.

#pragma OPENCL FP_CONTRACT OFF

#if defined(cl_khr_fp64)
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define RAYCAST_HAS_FP64 1
#endif

#ifndef STACK_SIZE
#define STACK_SIZE 128
#endif

// pbrt-v4 gamma(3) = 3u / (1 - 3u) with u = FLT_EPSILON / 2, the float unit roundoff.
#define GAMMA3 ((3.0f * 0.5f * FLT_EPSILON) / (1.0f - 3.0f * 0.5f * FLT_EPSILON))

#define STATUS_OK 0
#define STATUS_STACK_OVERFLOW 1

// Per-ray constants of both tests.
typedef struct {
    float o[3];      // origin, times the frame scale
    float d[3];      // direction, components below FLT_MIN flushed to 0
    float inv_d[3];  // 1/d (unused where d == 0)
    int kx, ky, kz;  // watertight permutation: kz = axis of max |d|
    float sx, sy, sz;  // watertight shear constants
    float scale;     // the frame's power of two
} Ray;

// Conservative slab test of one node (its box scaled into the frame); returns whether the
// segment [0, t_far] touches the box and writes the (clamped) entry distance.
static bool box_hit(__global const float* node_min, __global const float* node_max,
                    int node, const Ray* ray, float t_far, float* t_entry)
{
    float t0 = 0.0f;
    float t1 = t_far;
    for (int a = 0; a < 3; ++a) {
        const float lo = node_min[3 * node + a] * ray->scale;
        const float hi = node_max[3 * node + a] * ray->scale;
        if (ray->d[a] == 0.0f) {
            // Parallel to this slab: in it for every t, or never.
            if (ray->o[a] < lo || ray->o[a] > hi)
                return false;
            continue;
        }
        float t_near = (lo - ray->o[a]) * ray->inv_d[a];
        float t_far_axis = (hi - ray->o[a]) * ray->inv_d[a];
        if (t_near > t_far_axis) {
            const float swap = t_near;
            t_near = t_far_axis;
            t_far_axis = swap;
        }
        // Pad the far side so rounding never separates touching intervals.
        t_far_axis *= 1.0f + 2.0f * GAMMA3;
        t0 = t_near > t0 ? t_near : t0;
        t1 = t_far_axis < t1 ? t_far_axis : t1;
        if (t0 > t1)
            return false;
    }
    *t_entry = t0;
    return true;
}

#ifdef RAYCAST_HAS_FP64
// Knuth's TwoSum: *s = fl(a + b), *e the exact error (a + b == *s + *e).
static void two_sum(const double a, const double b, double* s, double* e)
{
    const double x = a + b;
    const double bv = x - a;
    const double av = x - bv;
    *e = (a - av) + (b - bv);
    *s = x;
}

// Whether p[0] + ... + p[5] == 0 exactly: Shewchuk's Grow-Expansion keeps the running sum as
// a non-overlapping expansion h, which is 0 iff every component is (its largest non-zero
// component outweighs all the smaller ones together).
static bool sum6_is_zero(const double* p)
{
    double h[6];
    for (int i = 0; i < 6; ++i) {
        double q = p[i];
        for (int j = 0; j < i; ++j)
            two_sum(q, h[j], &q, &h[j]);
        h[i] = q;
    }
    for (int i = 0; i < 6; ++i)
        if (h[i] != 0.0)
            return false;
    return true;
}
#endif

// Whether the triangle (as given, unscaled) has exactly zero area: (b - a) x (c - a) == 0.
// Each cross product component is the signed area of a projection onto an axis plane,
// a_i b_j - a_j b_i + b_i c_j - b_j c_i + c_i a_j - c_j a_i (no differences, which would
// round); a product of two floats is exact in double, and the sum of the six is tested for
// zero exactly. Without fp64, an approximation: the float cross product of the edges is
// exactly zero (coincident vertices, collinear along an axis; not every collinear triangle).
static bool zero_area(__global const float* tri)
{
    for (int k = 0; k < 3; ++k) {
        const int i = k + 1 == 3 ? 0 : k + 1;
        const int j = i + 1 == 3 ? 0 : i + 1;
#ifdef RAYCAST_HAS_FP64
        const double ai = tri[i], aj = tri[j], bi = tri[3 + i], bj = tri[3 + j],
                     ci = tri[6 + i], cj = tri[6 + j];
        double p[6];
        p[0] = ai * bj;
        p[1] = bi * cj;
        p[2] = ci * aj;
        p[3] = -(aj * bi);
        p[4] = -(bj * ci);
        p[5] = -(cj * ai);
        if (!sum6_is_zero(p))
            return false;
#else
        const float e1i = tri[3 + i] - tri[i], e1j = tri[3 + j] - tri[j];
        const float e2i = tri[6 + i] - tri[i], e2j = tri[6 + j] - tri[j];
        if (e1i * e2j - e1j * e2i != 0.0f)
            return false;
#endif
    }
    return true;
}

// Watertight ray-triangle test in the frame; returns t of the hit (scaled like every
// distance in the frame) or INFINITY (no t-range check).
static float triangle_hit(__global const float* tri, const Ray* ray)
{
    const int kx = ray->kx, ky = ray->ky, kz = ray->kz;
    const float s = ray->scale;
    // Step 1: vertices in the frame relative to the origin, in the ray's permuted axes.
    const float a_x = tri[kx] * s - ray->o[kx], a_y = tri[ky] * s - ray->o[ky],
                a_z = tri[kz] * s - ray->o[kz];
    const float b_x = tri[3 + kx] * s - ray->o[kx], b_y = tri[3 + ky] * s - ray->o[ky],
                b_z = tri[3 + kz] * s - ray->o[kz];
    const float c_x = tri[6 + kx] * s - ray->o[kx], c_y = tri[6 + ky] * s - ray->o[ky],
                c_z = tri[6 + kz] * s - ray->o[kz];
    // Step 2: shear so the ray runs along +z through the 2D origin.
    const float ax = a_x - ray->sx * a_z, ay = a_y - ray->sy * a_z;
    const float bx = b_x - ray->sx * b_z, by = b_y - ray->sy * b_z;
    const float cx = c_x - ray->sx * c_z, cy = c_y - ray->sy * c_z;
    // Step 3: the scaled barycentrics are the 2D edge functions at the origin.
    float u = cx * by - cy * bx;
    float v = ax * cy - ay * cx;
    float w = bx * ay - by * ax;
#ifdef RAYCAST_HAS_FP64
    // On an edge in float: decide the sign from the exact products in double.
    if (u == 0.0f || v == 0.0f || w == 0.0f) {
        u = (float)((double)cx * (double)by - (double)cy * (double)bx);
        v = (float)((double)ax * (double)cy - (double)ay * (double)cx);
        w = (float)((double)bx * (double)ay - (double)by * (double)ax);
    }
#endif
    // Step 4: inside iff all three share a sign; edges and vertices are inside.
    if ((u < 0.0f || v < 0.0f || w < 0.0f) && (u > 0.0f || v > 0.0f || w > 0.0f))
        return INFINITY;
    const float det = u + v + w;
    if (det == 0.0f)
        return INFINITY;
    // Step 5: interpolate the scaled z of the vertices; t = T / det.
    const float t_scaled = u * (ray->sz * a_z) + v * (ray->sz * b_z) + w * (ray->sz * c_z);
    const float t = t_scaled / det;
    if (!isfinite(t))
        return INFINITY;
    // Step 6: a zero-area triangle has no inside, whatever the noise in U, V, W says.
    return zero_area(tri) ? INFINITY : t;
}

__kernel void closest_hit(__global const float* node_min,
                          __global const float* node_max,
                          __global const int* left,
                          __global const int* right,
                          __global const int* first,
                          __global const int* count,
                          __global const int* prim_index,
                          __global const float* triangles,
                          __global const float* origins,
                          __global const float* directions,
                          __global const float* t_max,
                          const float scale,
                          const int ray_count,
                          __global float* out_t,
                          __global int* out_prim,
                          __global int* out_visits,
                          __global int* out_tests,
                          __global int* out_status)
{
    const int r = (int)get_global_id(0);
    if (r >= ray_count)
        return;

    // Step 1: ray setup (flush tiny components, reciprocals, watertight permutation/shear).
    Ray ray;
    bool valid = true;
    ray.scale = scale;
    for (int a = 0; a < 3; ++a) {
        ray.o[a] = origins[3 * r + a] * scale;  // inf if it overflows: an invalid ray
        float d = directions[3 * r + a];
        d = fabs(d) < FLT_MIN ? 0.0f : d;
        ray.d[a] = d;
        ray.inv_d[a] = d != 0.0f ? 1.0f / d : 0.0f;
        valid = valid && isfinite(ray.o[a]) && isfinite(d);
    }
    int kz = 0;
    if (fabs(ray.d[1]) > fabs(ray.d[kz])) kz = 1;
    if (fabs(ray.d[2]) > fabs(ray.d[kz])) kz = 2;
    valid = valid && ray.d[kz] != 0.0f;
    int kx = kz + 1 == 3 ? 0 : kz + 1;
    int ky = kx + 1 == 3 ? 0 : kx + 1;
    if (ray.d[kz] < 0.0f) {
        const int swap = kx;
        kx = ky;
        ky = swap;
    }
    ray.kx = kx;
    ray.ky = ky;
    ray.kz = kz;
    ray.sx = ray.d[kx] / ray.d[kz];
    ray.sy = ray.d[ky] / ray.d[kz];
    ray.sz = 1.0f / ray.d[kz];

    float best_t = t_max[r] * scale;  // in the frame, like every distance below
    int best_prim = -1;
    int visits = 0;
    int tests = 0;
    int status = STATUS_OK;

    int stack_node[STACK_SIZE];
    float stack_t[STACK_SIZE];
    int sp = 0;

    // Step 2: the root box.
    int node = -1;
    if (valid) {
        float t_root;
        visits = 1;
        if (box_hit(node_min, node_max, 0, &ray, best_t, &t_root))
            node = 0;
    }

    while (node >= 0) {
        if (left[node] >= 0) {
            // Step 3: interior node: test both children, go to the nearer hit one.
            const int c0 = left[node], c1 = right[node];
            float t0 = 0.0f, t1 = 0.0f;
            visits += 2;
            const bool hit0 = box_hit(node_min, node_max, c0, &ray, best_t, &t0);
            const bool hit1 = box_hit(node_min, node_max, c1, &ray, best_t, &t1);
            if (hit0 && hit1) {
                const bool first_near = t0 <= t1;
                if (sp == STACK_SIZE) {
                    status = STATUS_STACK_OVERFLOW;
                    break;
                }
                stack_node[sp] = first_near ? c1 : c0;
                stack_t[sp] = first_near ? t1 : t0;
                ++sp;
                node = first_near ? c0 : c1;
                continue;
            }
            if (hit0) { node = c0; continue; }
            if (hit1) { node = c1; continue; }
        } else {
            // Step 4: leaf: test every triangle, keep the nearest in (0, best_t).
            const int begin = first[node], end = begin + count[node];
            tests += end - begin;
            for (int slot = begin; slot < end; ++slot) {
                const int prim = prim_index[slot];
                const float t = triangle_hit(triangles + 9 * prim, &ray);
                if (t > 0.0f && t < best_t) {
                    best_t = t;
                    best_prim = prim;
                }
            }
        }
        // Step 5: pop the next entry that can still hold a nearer hit.
        node = -1;
        while (sp > 0) {
            --sp;
            if (stack_t[sp] <= best_t) {
                node = stack_node[sp];
                break;
            }
        }
    }

    out_t[r] = best_prim >= 0 ? best_t : INFINITY;  // in the frame: the host divides by scale
    out_prim[r] = best_prim;
    out_visits[r] = visits;
    out_tests[r] = tests;
    out_status[r] = status;
}
