// The live path (`GLRenderer.upload` / `render_uploaded`): the same shading as relight.frag.glsl
// from maps packed into one RGBA32UI texel per pixel, so each fragment makes one texture fetch.
// Replicates are stacked vertically in the packed texture and in the framebuffer (tile row r =
// replicate r; framebuffer row y = material row y, top first). Packing (see renderer.py):
//   x: diffuse r, g, b as 11, 11, 10-bit unorm      y: specular r, g, b, the same
//   z: unit normal x, y as 16-bit unorm of n·0.5+0.5 (z ≥ 0 rebuilt)   w: roughness, float bits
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

vec3 unpack_11_11_10(uint bits) {
    return vec3(float(bits & 2047u) / 2047.0, float((bits >> 11) & 2047u) / 2047.0, float(bits >> 22) / 1023.0);
}

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    uvec4 packed_texel = texelFetch(packed_maps, pixel, 0);
    ivec2 texel = ivec2(pixel.x, pixel.y % size);
    vec3 diffuse = unpack_11_11_10(packed_texel.x);
    vec3 specular = unpack_11_11_10(packed_texel.y);
    vec2 normal_xy = vec2(float(packed_texel.z & 65535u), float(packed_texel.z >> 16)) / 65535.0 * 2.0 - 1.0;
    vec3 normal = vec3(normal_xy, sqrt(max(0.0, 1.0 - dot(normal_xy, normal_xy))));
    float roughness = uintBitsToFloat(packed_texel.w);

    vec3 position = vec3(2.0 * (float(texel.x) + 0.5) / float(size) - 1.0,
                         1.0 - 2.0 * (float(texel.y) + 0.5) / float(size), 0.0);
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
