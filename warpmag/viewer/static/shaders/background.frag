// Rays that hit nothing: the light's background colour, brighter towards the top (shade_pixels).
uniform vec3 u_background;
out vec4 fragColor;
void main() {
    float sy = 2.0 * gl_FragCoord.y / u_viewport.y - 1.0;
    fragColor = vec4(linearToSrgb(u_background * (0.85 + 0.15 * sy)), 1.0);
}
