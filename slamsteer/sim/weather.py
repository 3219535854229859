"""The 15 weathers of CARLA 0.8, as named lighting/atmosphere parameters for the renderer.

Noon vs sunset is the sun's elevation, azimuth and colour; cloudy is diffuse light (a weak
directional term, a flat grey sky); wet is a darker road with specular water (Blinn-Phong sun
highlight and a Fresnel sky reflection on sealed ground texels); rain adds screen-space streaks,
haze toward a grey by distance (lower contrast) and blur, heaviest in HardRain.

Colours are linear RGB in [0, 1]; angles in degrees; distances in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from slamsteer.errors import UserError

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Weather:
    """Lighting and atmosphere of one weather.

    ``sun_elevation_deg``/``sun_azimuth_deg``: direction to the sun (azimuth counter-clockwise
    from world +x). ``sun_intensity`` scales the directional (diffuse + specular) term,
    ``ambient_intensity`` the hemispheric sky light; their ratio is the direct/diffuse split.
    ``cloudiness`` in [0, 1] flattens the sky toward ``cloud_color`` and hides the sun disc.
    ``wetness`` in [0, 1] darkens sealed ground and makes it a mirror (Fresnel, Blinn-Phong);
    ``puddles`` in [0, 1] how much standing water appears in low-frequency patches.
    ``rain`` in [0, 1] is the density/opacity of the streaks; ``fog_density`` (1/m) the haze
    extinction toward ``fog_color``; ``contrast`` < 1 compresses toward mid grey; ``blur_px``
    the blur radius in pixels of a 512-pixel-high image (scaled with the image height);
    ``noise_sigma`` the sensor noise (8-bit levels); ``exposure`` a final gain.
    """

    name: str
    sun_elevation_deg: float = 60.0
    sun_azimuth_deg: float = 135.0
    sun_color: RGB = (1.0, 0.97, 0.9)
    sun_intensity: float = 2.2
    ambient_intensity: float = 0.7
    sky_zenith: RGB = (0.18, 0.35, 0.75)
    sky_horizon: RGB = (0.65, 0.75, 0.9)
    cloudiness: float = 0.1
    cloud_color: RGB = (0.72, 0.74, 0.78)
    wetness: float = 0.0
    puddles: float = 0.0
    rain: float = 0.0
    fog_density: float = 0.0015
    fog_color: RGB = (0.7, 0.75, 0.82)
    contrast: float = 1.0
    blur_px: float = 0.0
    noise_sigma: float = 1.0
    exposure: float = 1.0

    def with_(self, **changes) -> Weather:
        """A copy with some parameters changed (e.g.
        ``get_weather('ClearNoon').with_(rain=0.3)``)."""
        return replace(self, **changes)


def _noon(name: str, **kw) -> Weather:
    return Weather(name=name, **kw)


def _sunset(name: str, **kw) -> Weather:
    base = dict(
        sun_elevation_deg=14.0,
        sun_azimuth_deg=200.0,
        sun_color=(1.0, 0.62, 0.32),
        sun_intensity=1.9,
        ambient_intensity=0.5,
        sky_zenith=(0.22, 0.3, 0.55),
        sky_horizon=(0.95, 0.62, 0.38),
        fog_color=(0.8, 0.62, 0.5),
        exposure=1.05,
    )
    base.update(kw)
    return Weather(name=name, **base)


_CLOUDY = dict(cloudiness=0.85, sun_intensity=0.35, ambient_intensity=1.25, noise_sigma=1.5)
_WET = dict(wetness=0.8, puddles=0.6)


def _mix(*dicts: dict) -> dict:
    out: dict = {}
    for d in dicts:
        out.update(d)
    return out


def _rain(level: str) -> dict:
    """Rain presets: streak density, haze, contrast loss and blur grow with the level."""
    return {
        "soft": dict(
            rain=0.25,
            wetness=0.7,
            puddles=0.5,
            fog_density=0.008,
            contrast=0.9,
            blur_px=0.6,
            noise_sigma=2.0,
        ),
        "mid": dict(
            rain=0.55,
            wetness=0.9,
            puddles=0.75,
            fog_density=0.018,
            contrast=0.8,
            blur_px=1.1,
            noise_sigma=2.5,
        ),
        "hard": dict(
            rain=1.0,
            wetness=1.0,
            puddles=1.0,
            fog_density=0.03,
            contrast=0.65,
            blur_px=2.0,
            noise_sigma=4.0,
        ),
    }[level]


_RAIN_LIGHT = dict(
    cloudiness=0.95,
    sun_intensity=0.12,
    ambient_intensity=1.15,
    fog_color=(0.6, 0.62, 0.65),
    cloud_color=(0.55, 0.57, 0.6),
)
_RAIN_LIGHT_SUNSET = dict(
    cloudiness=0.9,
    sun_intensity=0.25,
    ambient_intensity=0.85,
    fog_color=(0.55, 0.5, 0.5),
    cloud_color=(0.55, 0.48, 0.45),
)

#: The 15 CARLA 0.8 weathers, in CARLA's WeatherId order (0..14).
WEATHERS: dict[str, Weather] = {
    w.name: w
    for w in (
        # CARLA's Default is the town's own mild weather: a hazy mid-afternoon, some clouds.
        _noon(
            "Default",
            sun_elevation_deg=42.0,
            sun_azimuth_deg=250.0,
            cloudiness=0.4,
            sun_intensity=1.7,
            ambient_intensity=0.85,
            fog_density=0.004,
            sky_horizon=(0.72, 0.76, 0.84),
        ),
        _noon("ClearNoon"),
        _noon("CloudyNoon", **_CLOUDY),
        _noon("WetNoon", **_WET),
        _noon("WetCloudyNoon", **_mix(_CLOUDY, _WET)),
        _noon("MidRainyNoon", **_mix(_RAIN_LIGHT, _rain("mid"))),
        _noon(
            "HardRainNoon",
            **_mix(_RAIN_LIGHT, _rain("hard"), dict(ambient_intensity=0.95, sun_intensity=0.05)),
        ),
        _noon("SoftRainNoon", **_mix(_RAIN_LIGHT, _rain("soft"))),
        _sunset("ClearSunset"),
        _sunset(
            "CloudySunset",
            **_mix(
                _CLOUDY,
                dict(ambient_intensity=0.9, sun_intensity=0.4, cloud_color=(0.7, 0.6, 0.55)),
            ),
        ),
        _sunset("WetSunset", **_WET),
        _sunset(
            "WetCloudySunset",
            **_mix(
                _CLOUDY,
                _WET,
                dict(ambient_intensity=0.9, sun_intensity=0.4, cloud_color=(0.7, 0.6, 0.55)),
            ),
        ),
        _sunset("MidRainSunset", **_mix(_RAIN_LIGHT_SUNSET, _rain("mid"))),
        _sunset(
            "HardRainSunset",
            **_mix(
                _RAIN_LIGHT_SUNSET, _rain("hard"), dict(ambient_intensity=0.75, sun_intensity=0.1)
            ),
        ),
        _sunset("SoftRainSunset", **_mix(_RAIN_LIGHT_SUNSET, _rain("soft"))),
    )
}

WEATHER_NAMES: tuple[str, ...] = tuple(WEATHERS)


def get_weather(weather: str | Weather) -> Weather:
    """The :class:`Weather` of a CARLA 0.8 name (or the Weather itself).

    Raises :class:`UserError` naming the valid names for an unknown one.
    """
    if isinstance(weather, Weather):
        return weather
    try:
        return WEATHERS[weather]
    except (KeyError, TypeError):
        raise UserError(
            f"unknown weather {weather!r}; valid names: {', '.join(WEATHER_NAMES)}"
        ) from None
