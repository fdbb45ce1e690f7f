// Field lines: points (x, y) [m] on the plane z = u_z.
layout(location = 0) in vec2 a_xy;
uniform float u_z;
void main() {
    gl_Position = clipOf(vec3(a_xy, u_z) - u_eye);
}
