<?xml version="1.0" encoding="UTF-8"?>
<!-- Cyclone DDS for the TurtleBot 4's ROS 2 nodes (Nav2, realsense-ros) talking to gta-onboard.
     Point the nodes at it: CYCLONEDDS_URI=file:///etc/gta/cyclonedds.xml (deploy.sh installs it;
     the TurtleBot 4 reads /etc/turtlebot4/setup.bash, add the export there).
     640x480 colour and depth at 15 Hz are ~0.9 and ~0.6 MB/sample: the kernel must allow the
     8 MiB receive buffer asked for here (net.core.rmem_max in 90-gta.conf), or samples are lost
     without an error (DESIGN §7). -->
<CycloneDDS xmlns="https://cdds.io/config"
            xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
            xsi:schemaLocation="https://cdds.io/config https://raw.githubusercontent.com/eclipse-cyclonedds/cyclonedds/master/etc/cyclonedds.xsd">
  <Domain Id="any">
    <General>
      <Interfaces>
        <NetworkInterface autodetermine="true" priority="default" multicast="default"/>
      </Interfaces>
      <AllowMulticast>default</AllowMulticast>
      <MaxMessageSize>65500B</MaxMessageSize>
    </General>
    <Internal>
      <SocketReceiveBufferSize min="8MB"/>
      <SocketSendBufferSize min="2MB"/>
      <Watermarks>
        <WhcHigh>4MB</WhcHigh>
      </Watermarks>
    </Internal>
  </Domain>
</CycloneDDS>
