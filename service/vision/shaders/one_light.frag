#version 330 core
// pyrender's metallic-roughness shading (its mesh.frag) for the one case this
// project renders: one directional light, no shadows, no normal, occlusion,
// emissive or metallic-roughness textures. The same terms in the same order,
// so the images are the same bit for bit on llvmpipe; without the loops over
// four lights of each kind and their uniforms it shades about twice as fast.
// Chosen by renderer.py only when a pass fits that case (docs/performance.md).

struct DirectionalLight {
    vec3 color;
    float intensity;
    vec3 direction;
};

struct Material {
    vec3 emissive_factor;
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
#ifdef HAS_BASE_COLOR_TEX
    sampler2D base_color_texture;
#endif
};

uniform Material material;
uniform DirectionalLight directional_lights[1];
uniform vec3 cam_pos;
uniform vec3 ambient_light;

in vec3 frag_position;
#ifdef NORMAL_LOC
in vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
in vec2 uv_0;
#endif
#ifdef COLOR_0_LOC
in vec4 color_multiplier;
#endif

out vec4 frag_color;

const float PI = 3.141592653589793;
const float min_roughness = 0.04;

void main()
{
    float roughness = clamp(material.roughness_factor, min_roughness, 1.0);
    float metallic = clamp(material.metallic_factor, 0.0, 1.0);

    // Albedo, texels decoded from sRGB
    vec4 base_color = material.base_color_factor;
#ifdef HAS_BASE_COLOR_TEX
    vec4 texel = texture(material.base_color_texture, uv_0);
    vec3 b_less = step(vec3(0.04045), texel.xyz);
    vec3 lin = mix(texel.xyz / vec3(12.92),
                   pow((texel.xyz + vec3(0.055)) / vec3(1.055), vec3(2.4)), b_less);
    base_color = base_color * vec4(lin, texel.w);
#endif
    vec3 c_diff = mix(vec3(0.0), base_color.rgb * (1 - min_roughness), 1.0 - metallic);
    vec3 f0 = mix(vec3(min_roughness), base_color.rgb, metallic);

#ifdef NORMAL_LOC
    vec3 n = normalize(frag_normal);
#else
    vec3 n = normalize(cam_pos - frag_position);
#endif
    vec3 v = normalize(cam_pos - frag_position);
    vec3 l = normalize(-1.0 * directional_lights[0].direction);
    vec3 radiance = directional_lights[0].intensity * directional_lights[0].color;

    // Cook-Torrance: Schlick Fresnel, Smith-Schlick geometry, GGX distribution
    vec3 h = normalize(l + v);
    float nl = clamp(dot(n, l), 0.001, 1.0);
    float nv = clamp(abs(dot(n, v)), 0.001, 1.0);
    float nh = clamp(dot(n, h), 0.0, 1.0);
    float vh = clamp(dot(v, h), 0.0, 1.0);
    vec3 F = f0 + (1.0 - f0) * pow(clamp(1.0 - vh, 0.0, 1.0), 5.0);
    float r = roughness + 1.0;
    float k = r * r / 8.0;
    float G = (nv / (nv * (1.0 - k) + k)) * (nl / (nl * (1.0 - k) + k));
    float a = roughness * roughness;
    float a2 = a * a;
    float denom = (nh * nh * (a2 - 1.0) + 1.0);
    float D = a2 / (PI * denom * denom);
    vec3 diffuse_contrib = (1.0 - F) * c_diff / PI;
    vec3 spec_contrib = F * G * D / (4.0 * nl * nv + 0.001);

    vec4 color = vec4(nl * radiance * (diffuse_contrib + spec_contrib), 1.0);
    color.xyz += base_color.xyz * ambient_light;
    color.xyz += material.emissive_factor * material.emissive_factor;
#ifdef COLOR_0_LOC
    color *= color_multiplier;
#endif
    frag_color = clamp(vec4(pow(color.xyz, vec3(1.0/2.2)), color.a * base_color.a), 0.0, 1.0);
}
