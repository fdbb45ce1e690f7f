// A scene solid (plate, magnet, coil turn, wire) drawn as its local bounding box; the fragment
// shader ray-casts the exact solid inside it. Only back faces are drawn, so the box covers the
// solid's whole image even with the eye inside the box.
layout(location = 0) in vec3 a_corner; // unit cube corner in [-1, 1]^3
uniform vec3 u_pc;    // centre relative to the eye
uniform vec4 u_pq;    // local to world
uniform vec3 u_pext;  // local half extent of the box
void main() {
    gl_Position = clipOf(u_pc + quatRotate(u_pq, a_corner * u_pext * 1.002));
}
