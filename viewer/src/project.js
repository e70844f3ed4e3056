// Pinhole projection of world segments into a frame (OpenCV camera: x right, y down, z
// forward), clipped at a near plane; the same rule as sdk/visualize.project_segments.

const NEAR = 0.05; // metres

/** World-to-camera [R | t] (3x4) of a rigid 4x4 camera-to-world pose. */
export function worldToCamera(pose) {
  const R = [0, 1, 2].map((i) => [0, 1, 2].map((j) => pose[j][i])); // R^T
  const t = [pose[0][3], pose[1][3], pose[2][3]];
  return R.map((row) => [...row, -(row[0] * t[0] + row[1] * t[1] + row[2] * t[2])]);
}

function toCamera(w2c, p) {
  return w2c.map((r) => r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + r[3]);
}

function toPixel(K, c) {
  return [(K[0][0] * c[0] + K[0][1] * c[1]) / c[2] + K[0][2], (K[1][1] * c[1]) / c[2] + K[1][2]];
}

/** Pixel end points [[u, v], [u, v]] of world segment a-b, or null when behind the camera. */
export function projectSegment(K, w2c, a, b) {
  let p = toCamera(w2c, a);
  let q = toCamera(w2c, b);
  if (p[2] < NEAR && q[2] < NEAR) return null;
  if (p[2] < NEAR || q[2] < NEAR) {
    const t = (NEAR - p[2]) / (q[2] - p[2]);
    const cut = [0, 1, 2].map((k) => p[k] + t * (q[k] - p[k]));
    if (p[2] < NEAR) p = cut;
    else q = cut;
  }
  return [toPixel(K, p), toPixel(K, q)];
}

/** World corners (4 x [x, y, z]) of a frame's image rectangle at `depth` metres. */
export function frustumCorners(K, pose, width, height, depth) {
  const fx = K[0][0], fy = K[1][1], cx = K[0][2], cy = K[1][2];
  return [[0, 0], [width, 0], [width, height], [0, height]].map(([u, v]) => {
    const c = [((u - cx) / fx) * depth, ((v - cy) / fy) * depth, depth];
    return [0, 1, 2].map((i) => pose[i][0] * c[0] + pose[i][1] * c[1] + pose[i][2] * c[2] + pose[i][3]);
  });
}

/** Distance from point (x, y) to the segment [a, b] in pixels. */
export function segmentDistance(x, y, a, b) {
  const dx = b[0] - a[0], dy = b[1] - a[1];
  const len2 = dx * dx + dy * dy;
  const t = len2 > 0 ? Math.max(0, Math.min(1, ((x - a[0]) * dx + (y - a[1]) * dy) / len2)) : 0;
  return Math.hypot(x - a[0] - t * dx, y - a[1] - t * dy);
}
