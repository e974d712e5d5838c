#!/usr/bin/env bash
# An SROS2 keystore made with openssl alone (what `ros2 security create_keystore` and
# `create_enclave` make), for the cvf_ros nodes: one CA (identity and permissions), and per
# enclave an identity certificate, the signed governance and permissions that allow it exactly
# the topics and services it uses. Usage: make_keystore.sh KEYSTORE [DOMAIN_ID]
# Then run each node with ROS_SECURITY_KEYSTORE=KEYSTORE ROS_SECURITY_ENABLE=true
# ROS_SECURITY_STRATEGY=Enforce and `--ros-args --enclave /cvf_trainer` (or /cvf_policy,
# /cvf_sim). See docs/security.md.
set -euo pipefail
keystore="${1:?usage: make_keystore.sh KEYSTORE [DOMAIN_ID]}"
domain="${2:-0}"
days=3650
mkdir -p "$keystore"/{public,private,enclaves}
umask 077

if [ ! -f "$keystore/private/ca.key.pem" ]; then
  openssl ecparam -name prime256v1 -genkey -noout -out "$keystore/private/ca.key.pem"
  openssl req -x509 -new -key "$keystore/private/ca.key.pem" -sha256 -days "$days" \
    -subj '/CN=cvf_ros_ca' -out "$keystore/public/ca.cert.pem"
fi
umask 022
chmod 700 "$keystore/private"
chmod 644 "$keystore/public/ca.cert.pem"
for name in identity_ca permissions_ca; do
  cp "$keystore/public/ca.cert.pem" "$keystore/public/$name.cert.pem"
done

sign() {   # sign XML with the permissions CA (S/MIME, as DDS Security wants)
  openssl smime -sign -text -in "$1" -out "$2" -signer "$keystore/public/ca.cert.pem" \
    -inkey "$keystore/private/ca.key.pem"
}

# Governance: no unauthenticated participant, access control on join, every topic's reads and
# writes checked, discovery and data encrypted.
cat > "$keystore/enclaves/governance.xml" <<EOF
<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
     xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
      <domains><id>$domain</id></domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
      <rtps_protection_kind>SIGN</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>ENCRYPT</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
EOF
sign "$keystore/enclaves/governance.xml" "$keystore/enclaves/governance.p7s"

topics() { for t in "$@"; do printf '          <topic>%s</topic>\n' "$t"; done; }

# enclave NAME "published topics" "subscribed topics" (DDS names: rt/ topics, rq/ and rr/
# service requests and replies; ros_discovery_info and parameter services as every node has).
enclave() {
  local name="$1" dir="$keystore/enclaves/$1"
  mkdir -p "$dir"
  local common_pub="rt/rosout rt/parameter_events ros_discovery_info rr/$name/*"
  local common_sub="rt/parameter_events ros_discovery_info rq/$name/*"
  if [ ! -f "$dir/key.pem" ]; then
    (umask 077 && openssl ecparam -name prime256v1 -genkey -noout -out "$dir/key.pem")
  fi
  openssl req -new -key "$dir/key.pem" -subj "/CN=$name" -out "$dir/req.csr"
  openssl x509 -req -in "$dir/req.csr" -CA "$keystore/public/ca.cert.pem" \
    -CAkey "$keystore/private/ca.key.pem" -CAcreateserial -sha256 -days "$days" \
    -out "$dir/cert.pem" 2>/dev/null
  rm -f "$dir/req.csr"
  cp "$keystore/public/identity_ca.cert.pem" "$keystore/public/permissions_ca.cert.pem" \
    "$keystore/enclaves/governance.p7s" "$dir/"
  # shellcheck disable=SC2086
  cat > "$dir/permissions.xml" <<EOF
<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
     xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="$name">
      <subject_name>CN=$name</subject_name>
      <validity>
        <not_before>$(date -u +%Y-%m-%dT%H:%M:%S)</not_before>
        <not_after>$(date -u -d "+$days days" +%Y-%m-%dT%H:%M:%S)</not_after>
      </validity>
      <allow_rule>
        <domains><id>$domain</id></domains>
        <publish><topics>
$(topics $common_pub $2)
        </topics></publish>
        <subscribe><topics>
$(topics $common_sub $3)
        </topics></subscribe>
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
EOF
  sign "$dir/permissions.xml" "$dir/permissions.p7s"
}

enclave cvf_trainer 'rt/model rt/diagnostics rt/cvf_trainer/*' 'rt/demonstrations rt/pose'
enclave cvf_policy 'rt/cmd_vel rt/cvf_policy/* rt/diagnostics' 'rt/pose rt/model rt/goal'
enclave cvf_sim 'rt/pose' 'rt/cmd_vel'
echo "keystore $keystore: enclaves /cvf_trainer /cvf_policy /cvf_sim for domain $domain"
