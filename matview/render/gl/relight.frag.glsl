// Relights replicates stacked vertically in one tile column: tile row r shows replicate
// first_replicate + r.
// The maps sit in a texture array, three layers per replicate:
// (diffuse.rgb, roughness), (specular.rgb, unused), (normal.xyz, unused).
// Framebuffer row y shows material row y (row 0 = the top of the material, y = +1), so a
// bottom-up glReadPixels yields the image top row first.
uniform sampler2DArray maps;
uniform ivec2 origin;      // lower-left framebuffer pixel of this draw's tile column
uniform int size;          // tile size S (pixels per side)
uniform int first_replicate;  // replicate shown in the bottom tile row
uniform vec3 light_pos;
uniform vec3 camera_pos;
uniform float exposure;
uniform float inv_gamma;   // 1/gamma, or 0 to keep the output linear
uniform bool clip_output;

out vec4 color;

void main() {
    ivec2 local = ivec2(gl_FragCoord.xy) - origin;
    int row = local.y / size;
    ivec2 texel = ivec2(local.x, local.y - row * size);
    int replicate = first_replicate + row;
    vec4 diffuse_roughness = texelFetch(maps, ivec3(texel, 3 * replicate), 0);
    vec3 specular = texelFetch(maps, ivec3(texel, 3 * replicate + 1), 0).rgb;
    vec3 normal = texelFetch(maps, ivec3(texel, 3 * replicate + 2), 0).xyz;

    vec3 position = vec3(2.0 * (float(texel.x) + 0.5) / float(size) - 1.0,
                         1.0 - 2.0 * (float(texel.y) + 0.5) / float(size), 0.0);
    vec3 wi = safe_normalize(light_pos - position);
    vec3 wo = safe_normalize(camera_pos - position);
    vec3 radiance = shade_ggx(diffuse_roughness.rgb, specular, diffuse_roughness.a, normal, wi, wo) * exposure;
    if (clip_output || inv_gamma > 0.0) {
        radiance = clamp(radiance, 0.0, 1.0);
    }
    if (inv_gamma > 0.0) {
        radiance = pow(radiance, vec3(inv_gamma));
    }
    color = vec4(radiance, 1.0);
}
