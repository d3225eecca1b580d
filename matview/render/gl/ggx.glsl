// GGX shading of DESIGN §3, the same formulas as matview.render.shade:
// returns π·f·(n·wi) = D·G·F/4·(n·wi)·π + diffuse·(n·wi) for unit wi (to the light), wo (to the camera).
const float PI = 3.14159265358979323846;
const float EPS = 1e-8;

vec3 safe_normalize(vec3 v) {
    return v / max(length(v), 1e-12);
}

float floored_dot(vec3 a, vec3 b) {
    return max(dot(a, b), EPS);
}

vec3 shade_ggx(vec3 diffuse, vec3 specular, float roughness, vec3 normal, vec3 wi, vec3 wo) {
    diffuse = clamp(diffuse, 0.0, 1.0);
    specular = clamp(specular, 0.0, 1.0);
    roughness = clamp(roughness, 0.01, 1.0);
    normal = safe_normalize(normal);
    if (normal.z < 0.0) {
        normal = -normal;
    }
    vec3 halfway = safe_normalize(wi + wo);
    float n_dot_h = floored_dot(normal, halfway);
    float n_dot_wi = floored_dot(normal, wi);
    float n_dot_wo = floored_dot(normal, wo);
    float wo_dot_h = floored_dot(wo, halfway);

    float alpha = roughness * roughness;
    float alpha2 = alpha * alpha;
    float denominator = max(n_dot_h * n_dot_h * (alpha2 - 1.0) + 1.0, EPS);
    float distribution = alpha2 / (PI * denominator * denominator);
    vec3 fresnel = specular + (1.0 - specular) * exp2((-5.55473 * wo_dot_h - 6.98316) * wo_dot_h);
    float k = max(alpha * 0.5, EPS);
    float geometry = 1.0 / ((n_dot_wi * (1.0 - k) + k) * (n_dot_wo * (1.0 - k) + k));
    return (distribution * geometry * PI * 0.25) * fresnel * n_dot_wi + diffuse * n_dot_wi;
}
