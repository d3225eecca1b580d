// The live path (`GLRenderer.upload` / `render_uploaded`): the same shading as relight.frag.glsl
// from maps packed into one RGBA32UI texel per pixel (packed.glsl), so each fragment makes one
// texture fetch. Replicates are stacked vertically in the packed texture and in the framebuffer
// (tile row r = replicate r; framebuffer row y = material row y, top first).
uniform usampler2D packed_maps;
uniform int size;
uniform vec3 light_pos;
uniform vec3 camera_pos;
uniform float exposure;
uniform float inv_gamma;   // 1/gamma, or 0 to keep the output linear
// Environment lighting: env_count > 0 sums distant lights (unit directions, RGB weights)
// instead of the point light at light_pos.
const int MAX_ENV_LIGHTS = 32;
uniform int env_count;
uniform vec3 env_directions[MAX_ENV_LIGHTS];
uniform vec3 env_weights[MAX_ENV_LIGHTS];

out vec4 color;

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    uvec4 packed_texel = texelFetch(packed_maps, pixel, 0);
    ivec2 texel = ivec2(pixel.x, pixel.y % size);
    vec3 diffuse, specular, normal;
    float roughness;
    unpack_maps(packed_texel, diffuse, specular, normal, roughness);
    vec3 position = material_position(texel, size);
    vec3 wo = safe_normalize(camera_pos - position);
    vec3 shaded = vec3(0.0);
    if (env_count > 0) {
        for (int k = 0; k < env_count; ++k) {
            shaded += shade_ggx(diffuse, specular, roughness, normal, env_directions[k], wo) * env_weights[k];
        }
    } else {
        shaded = shade_ggx(diffuse, specular, roughness, normal, safe_normalize(light_pos - position), wo);
    }
    vec3 radiance = clamp(shaded * exposure, 0.0, 1.0);
    if (inv_gamma > 0.0) {
        radiance = pow(radiance, vec3(inv_gamma));
    }
    color = vec4(radiance, 1.0);
}
